# The tuning screen of the 3D quadrotor (docs/quad3d.md, "The tuning screen"): three candidates per
# method, each flown on the same conditions and seeds and chosen by one rule:
#   python scripts/sweep.py --plant quad3d --candidates ros2_ws/src/t2s_tools/config/screen_quad3d.yaml \
#       --conditions circle/combined --seeds 100-104 --duration 40 --rule clean_error \
#       --max-thrust-rate-rms 0.07 --jobs 2
# Format (t2s_tools.experiments.screen): {method: {candidate: {method: {load_method overrides},
# estimator: {EstimatorConfig fields}}}}, each over the method's plant_overrides.quad3d entry of
# methods.yaml (the Jacobian penalties stay those of that entry). The schedules are written out in
# full: planar is methods.yaml's t2s_fast + t2s_slow; quad3d_fast_b4 its quad3d_fast + quad3d_slow
# (the follow-up's, the screen's choice); quad3d the same with a fast batch of 16; all_params is
# its all_params; slow_all and fast_all_e10 put quad3d_slow's and the batch-16 fast update's
# settings on every parameter.

t2s:   # the two-timescale schedule
  planar:
    method:
      schedules:
        - &t2s_fast {sets: [fast], every_steps: 5, batch_size: 32, batch_mode: latest, lr: 1.0e-2, iterations: 20}
        - &t2s_slow {sets: [slow], every_steps: 25, batch_size: 128, batch_mode: uniform, recent_fraction: 0.25, lr: 1.0e-3, iterations: 20}
  quad3d:
    method:
      schedules:
        - &fast_b16 {sets: [fast], every_steps: 2, batch_size: 16, batch_mode: latest, lr: 1.0e-3, iterations: 5}
        - &quad3d_slow {sets: [slow], every_steps: 50, batch_size: 64, batch_mode: fifo_reservoir, fifo_size: 50, reservoir_size: 50, lr: 1.0e-3, iterations: 20}
  quad3d_fast_b4:
    method:
      schedules:
        - &fast_b4 {<<: *fast_b16, batch_size: 4}
        - *quad3d_slow

t2s_no_time:   # the same candidates as t2s
  planar: {method: {schedules: [*t2s_fast, *t2s_slow]}}
  quad3d: {method: {schedules: [*fast_b16, *quad3d_slow]}}
  quad3d_fast_b4: {method: {schedules: [*fast_b4, *quad3d_slow]}}

neural:   # one schedule over all parameters
  all_params:
    method:
      schedules:
        - &all_params {sets: [fast, slow], every_steps: 25, batch_size: 32, batch_mode: latest, lr: 1.0e-3, iterations: 20}
  slow_all:       # quad3d_slow's settings on every parameter
    method:
      schedules:
        - &slow_all {<<: *quad3d_slow, sets: [fast, slow]}
  fast_all_e10:   # the batch-16 fast update's settings on every parameter, every 10 steps
    method:
      schedules:
        - &fast_all_e10 {<<: *fast_b16, sets: [fast, slow], every_steps: 10}

t2s_one_scale:   # the same candidates as neural
  all_params: {method: {schedules: [*all_params]}}
  slow_all: {method: {schedules: [*slow_all]}}
  fast_all_e10: {method: {schedules: [*fast_all_e10]}}

ssi:   # the gradient step of its one-sample SGD update
  lr_0.02: {method: {schedules.fast.lr: 0.02}}
  lr_0.05: {method: {schedules.fast.lr: 0.05}}
  lr_0.1: {method: {schedules.fast.lr: 0.1}}

stgp:   # the noise variance of the GP's targets, (rad/s^2)^2 for the angular outputs
  noise_4: {method: {gp.noise_variance: 4.0}}
  noise_40: {method: {gp.noise_variance: 40.0}}
  noise_400: {method: {gp.noise_variance: 400.0}}

dob:   # the estimator's disturbance random-walk density: the plant's (0.2 m/s^2, 5 rad/s^2 per
       # sqrt(s); ESTIMATOR_DEFAULTS in t2s_common/plants/quad3d.py) times 0.3, 1 and 3
  dist_x0.3: {estimator: {disturbance_std: [0.06, 0.06, 0.06, 1.5, 1.5, 1.5]}}
  dist_x1: {estimator: {disturbance_std: [0.2, 0.2, 0.2, 5.0, 5.0, 5.0]}}
  dist_x3: {estimator: {disturbance_std: [0.6, 0.6, 0.6, 15.0, 15.0, 15.0]}}
