# Parameters of controller_node (defaults; override with --ros-args -p name:=value).
# Generated from PARAMS in t2s_controller/controller_node_params.py by scripts/update_node_configs.py.
controller_node:
  ros__parameters:
    # method: nominal, neural, t2s_no_time, t2s_one_scale, t2s, oracle, dob, ssi, stgp
    method: 'nominal'
    # vehicle: planar, quad3d; empty = the episode's
    plant: ''
    # control steps by which the received state lags the truth; the state is predicted forward over them with the commands already sent; -1 = the episode's
    measurement_delay_steps: -1
    # the state solved on: sensor (/t2s/state, the delay compensated here) or estimate (/t2s/estimate of the estimator node: the current state, no delay to compensate)
    state_source: 'sensor'
    # reference: stabilization, circle, figure8, hover (the plant's); empty = the episode's
    task: ''
    # lockstep (wait for due weight updates) or realtime (never wait); empty = the episode's
    mode: ''
    # episode length (s); states at or after it are not answered; NaN = the episode's
    duration_s: .nan
    # rate of the states this node answers; NaN = the episode's
    control_rate_hz: .nan
    # MPC shooting intervals N
    horizon_steps: 20
    # MPC prediction horizon t_p (s)
    horizon_s: 1.0
    # MPC state weights, comma-separated in the plant's state order; empty = the plant's defaults
    q_diag: ''
    # MPC input weights, comma-separated in the plant's input order; empty = the plant's defaults
    r_diag: ''
    # CasADi conic plugin of the condensed QP
    qp_solver: 'daqp'
    # Gauss-Newton iterations of a cold start
    init_iterations: 10
    # lockstep: longest wall-time wait for a due weight update
    weight_timeout_s: 1.0
    # realtime: re-solve an answered state with weights that arrived after it only within this share of a control period after the state arrived; later, the new command would reach the simulator after its step is taken (a 3D step leaves the controller 18 of 20 ms) and only delay the next state
    resolve_within_periods: 0.6
    # resynchronise on states rejected for their stamp order after this long without an admitted one (wall s; below the sim's command_timeout_s)
    resync_after_s: 0.5
    # lower bound of each thrust (N) of the MPC model; NaN = the plant's
    thrust_min_n: .nan
    # upper bound of each thrust (N) of the MPC model; NaN = the plant's
    thrust_max_n: .nan
    # take states only once each output topic (command, reference, diagnostics) has this many subscribers (lockstep start-up handshake)
    wait_output_subscribers: 0
    # true disturbance (oracle only), one of the plant's (planar: none, linear, periodic, polynomial, linear_step, payload); empty = the episode's (with its amplitude, period and slope)
    disturbance: ''
    # true disturbance protocol (oracle only); empty = the episode's
    protocol: ''
    # true amplitude (oracle, disturbance set); NaN = protocol default
    amplitude: .nan
    # true period (oracle, disturbance set); NaN = protocol default
    period_s: .nan
    # true slope (oracle, disturbance set); NaN = protocol default
    slope: .nan
    # publish the predicted trajectory and the reference over the horizon of every solve as nav_msgs/Path (for a viewer)
    publish_paths: true
    # check every learned update on the latest samples before use (envelope, no worse than the weights in use) and fall back to the nominal model when the flight degrades
    safety_gate: true
    # safety gate: largest linear-acceleration residual an update may predict on the latest samples (m/s^2; 3 g)
    gate_max_linear_mps2: 29.41995
    # safety gate: largest angular-acceleration residual an update may predict (rad/s^2)
    gate_max_angular_radps2: 500.0
    # safety gate: an update may predict the latest samples worse than the weights in use by at most this RMS error (plus gate_margin_ratio of theirs)
    gate_margin_mps2: 0.1
    # safety gate: relative part of that allowance
    gate_margin_ratio: 0.5
    # safety gate: latest transitions an update is judged on; also the shortest nominal fallback (control steps)
    gate_window: 50
    # safety gate: below this many transitions only the envelope is checked
    gate_min_samples: 5
    # safety gate: while updates flow (one accepted within gate_window steps), reject a version more than this far ahead of the newest
    gate_max_version_jump: 50
    # failed solves in a row that switch to the nominal model
    fallback_qp_failures: 3
    # position error growth above the episode's smallest that switches to the nominal model (m); NaN = the plant's (planar 0.5, quad3d 0.1)
    fallback_error_growth_m: .nan
    # switch to the nominal model when the flight degrades; false = the learned method alone (degradations are counted and logged)
    fallback_enabled: true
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
