# The tuning screen of the planar plant's baselines (docs/design.md, "The tuning screen"): three
# candidates per method, flown on Table 1's conditions and chosen by the rule of the 3D screen:
#   python scripts/sweep.py --plant planar --protocol scaled --candidates \
#       ros2_ws/src/t2s_tools/config/screen_planar.yaml --methods ssi stgp \
#       --conditions stabilization/linear stabilization/periodic --seeds 100-104 --duration 20 \
#       --rule clean_error --jobs 2
# The paper's methods (neural, t2s and its ablations) keep the paper's settings on this plant; dob
# does not fly it (no estimator). Format: t2s_tools.experiments.screen.

ssi:   # the gradient step of its one-sample SGD update (methods.yaml: 0.25)
  lr_0.1: {method: {schedules.fast.lr: 0.1}}
  lr_0.25: {method: {schedules.fast.lr: 0.25}}
  lr_0.5: {method: {schedules.fast.lr: 0.5}}

stgp:  # the noise variance of the GP's targets (methods.yaml: 0.36)
  noise_0.036: {method: {gp.noise_variance: 0.036}}
  noise_0.36: {method: {gp.noise_variance: 0.36}}
  noise_3.6: {method: {gp.noise_variance: 3.6}}
