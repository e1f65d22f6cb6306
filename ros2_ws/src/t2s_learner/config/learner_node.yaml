# Parameters of learner_node (defaults; override with --ros-args -p name:=value).
# Generated from PARAMS in t2s_learner/learner_node.py by scripts/update_node_configs.py.
learner_node:
  ros__parameters:
    # learned method: neural, t2s_no_time, t2s_one_scale, t2s, ssi, stgp
    method: 't2s'
    # vehicle: planar, quad3d; '' = the episode's
    plant: ''
    # control steps by which the received states lag the truth (the learner pairs them with the command applied that many steps earlier); -1 = the episode's
    measurement_delay_steps: -1
    # the states the samples pair: sensor (/t2s/state, with the command applied the measurement delay earlier) or estimate (/t2s/estimate of the estimator node: the current state, with the command applied over its step)
    state_source: 'sensor'
    # seed of the network initialisation and batch sampling; -1 = the episode's
    seed: -1
    # rate of states and commands (finite-difference step); NaN = the episode's
    control_rate_hz: .nan
    # samples kept (the latest)
    buffer_capacity: 5000
    # torch intra-op threads
    torch_threads: 1
    # weight of the penalty on the residual's state Jacobian |dr/dx|^2 in every update's loss (0 = none); NaN = the method's
    jacobian_penalty: .nan
    # weight of the penalty on the residual's input Jacobian |dr/du|^2 in every update's loss (0 = none); NaN = the method's
    input_jacobian_penalty: .nan
    # take states only once each output topic (weights, diagnostics) has this many subscribers (lockstep start-up handshake)
    wait_output_subscribers: 0
    # skip an incomplete sample after this long (wall s) once a later one is complete
    gap_timeout_s: 0.5
    # added to every published version (a restarted learner starts above the versions already in use)
    version_offset: 0
    # CPUs this process may run on, as a taskset bit mask (1 = CPU 0, 2 = CPU 1, 3 = both); 0 = any
    cpu_mask: 0
    # SCHED_FIFO priority 1-99 for this process; 0 = normal scheduling (needs CAP_SYS_NICE, else a warning)
    realtime_priority: 0
    # niceness -20..19 of every thread of this process under the normal policy (negative = favoured over normal processes; needs CAP_SYS_NICE, else a warning); 0 = unchanged
    nice: 0
    # mlockall the process (current and future pages): no page fault stalls on reclaimed pages (needs CAP_IPC_LOCK, else a warning)
    lock_memory: false
    # after the node is built, freeze the Python heap out of the garbage collector (gc.freeze): collections then scan only what the episode allocates
    gc_freeze: true
    # configure and activate at start-up (false: wait for lifecycle transitions, e.g. from run_stack.py)
    autostart: true
