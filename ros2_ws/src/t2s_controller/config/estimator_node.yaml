# Parameters of estimator_node (defaults; override with --ros-args -p name:=value).
# Generated from PARAMS in t2s_controller/estimator_node.py by scripts/update_node_configs.py.
estimator_node:
  ros__parameters:
    # vehicle: planar, quad3d; empty = the episode's
    plant: ''
    # rate of the measurements; NaN = the episode's
    control_rate_hz: .nan
    # control steps by which the sensor lags the truth; -1 = the plant's sensor model
    delay_steps: -1
    # sensor noise per error component, comma-separated; empty = the plant's
    measurement_std: ''
    # correlation time of the sensor noise (s); NaN = the plant's
    measurement_time_constant_s: .nan
    # process noise density per error component (per sqrt(s)); empty = the plant's
    process_std: ''
    # random-walk density of the acceleration disturbances; empty = the plant's
    disturbance_std: ''
    # initial uncertainty per error component; empty = the plant's
    initial_std: ''
    # initial uncertainty of the disturbances; empty = the plant's
    initial_disturbance_std: ''
    # take measurements only once the estimate topic has this many subscribers (lockstep start-up handshake)
    wait_output_subscribers: 0
    # also publish the disturbance estimate as a wrench (force N world frame, torque N m body frame) on /t2s/estimate/disturbance_wrench, stamped as the estimate (the dob controller's input)
    publish_disturbance: false
    # with publish_disturbance: take measurements only once the wrench topic has this many subscribers too (lockstep start-up handshake)
    wait_disturbance_subscribers: 0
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
