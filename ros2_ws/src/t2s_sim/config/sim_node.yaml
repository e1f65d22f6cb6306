# Parameters of sim_node (defaults; override with --ros-args -p name:=value).
# Generated from PARAMS in t2s_sim/sim_node.py by scripts/update_node_configs.py.
sim_node:
  ros__parameters:
    # the vehicle: planar, quad3d
    plant: 'planar'
    # lockstep (simulator is the clock) or realtime (wall-clock paced)
    mode: 'lockstep'
    # episode length in seconds of sim time
    duration_s: 20.0
    # PyBullet step rate (an integer multiple of the control rate); NaN = the plant's (planar 250, quad3d 500)
    physics_rate_hz: .nan
    # rate of states and commands
    control_rate_hz: 50.0
    # episode seed: initial state, disturbance and every effect's noise
    seed: 42
    # reference the controller tracks, per plant: planar: stabilization, circle, figure8; quad3d: hover, circle, figure8
    task: 'stabilization'
    # disturbance kind (quad3d: the wind scenario), per plant: planar: none, linear, periodic, polynomial, linear_step, payload; quad3d: none, mwi, tii, combined, strong
    disturbance: 'periodic'
    # disturbance magnitudes: scaled (x100, default) or paper
    protocol: 'scaled'
    # disturbance amplitude A (m/s^2); NaN = protocol default
    amplitude: .nan
    # disturbance period T (s); NaN = protocol default
    period_s: .nan
    # linear slope kappa (m/s^3); NaN = protocol default
    slope: .nan
    # disturbance noise sigma (m/s^2); NaN = protocol default
    noise_std: .nan
    # state subscribers to wait for before step 0
    wait_subscribers: 1
    # applied-command subscribers to wait for before step 0, all of them (the monitor, learner, estimator, recorder, markers node)
    wait_applied_subscribers: 0
    # /clock, disturbance and ground-truth subscribers (recorder) to wait for before step 0 (the least of each)
    wait_output_subscribers: 0
    # ground-truth subscribers to wait for before step 0, all of them (the monitor, recorder, markers node); at least wait_output_subscribers
    wait_truth_subscribers: 0
    # disturbance subscribers to wait for before step 0, all of them (the recorder, a measuring oracle, the markers node); at least wait_output_subscribers
    wait_disturbance_subscribers: 0
    # give up waiting for subscribers after this long (wall s)
    startup_timeout_s: 60.0
    # lockstep: wall time to wait for a command before failsafe
    command_timeout_s: 2.0
    # lockstep: re-publish the waiting state this often (wall s)
    resend_period_s: 0.2
    # lockstep: consecutive timeouts that end the episode
    max_timeouts: 5
    # realtime: steps to hold the last command before failsafe
    hold_steps: 5
    # realtime: a state published with more than this (wall s) of its period lost (a stall) restarts the control period from its publication, so the controller still gets a full period for it; 0 = phase-locked ticks (after a stall the next tick comes early, on the old phase)
    rephase_after_s: 0.005
    # realtime: when the simulator itself was stalled (its tick more than 2 ms late) and the command is missing, wait this long (wall s) for it before stepping without it: the controller lost its window in the same stall; 0 = step at once
    stall_grace_s: 0.005
    # lower bound of each rotor's thrust (N), the plant's actuator limit (commands are clipped to it); NaN = the plant's (planar 0.0563, quad3d 0.0281)
    thrust_min_n: .nan
    # upper bound of each rotor's thrust (N), the plant's actuator limit; NaN = the plant's (planar 0.2967, quad3d 0.1488)
    thrust_max_n: .nan
    # quad3d: drag of each rotor in the local relative airflow
    rotor_drag: true
    # quad3d: first-order motor response (25 ms)
    motor_lag: true
    # quad3d: per-rotor thrust gain error, drawn per episode
    motor_gain_error: true
    # quad3d: correlated thrust noise
    thrust_noise: true
    # quad3d: control steps by which /t2s/state lags the true state (0 = none; planar: always 0)
    measurement_delay_steps: 1
    # quad3d: correlated noise on the measured state
    measurement_noise: true
    # quad3d: a ground plane at z = 0
    ground: true
    # quad3d: a ground contact faster than this ends the episode as ground_impact (m/s)
    touchdown_speed_mps: 1.0
    # quad3d: a tilt of the body z axis past this ends the episode as flipped (deg)
    max_tilt_deg: 90.0
    # quad3d: leaving |x|, |y| <= this or z <= this ends the episode as geofence (m)
    geofence_m: 10.0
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
