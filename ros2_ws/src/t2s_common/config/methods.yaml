# Method parameter sets of the T2S-MPC stack (docs/design.md, "The six methods"). Loaded by
# t2s_common.core.methods.load_method(name, overrides); every value can be overridden there.
#
# network:    null (no residual) or {hidden: [widths], use_time: bool, embed_dim: d}
#             input [x(6), u(2), psi(d) if use_time] -> ReLU hidden layers -> linear 3 outputs.
# schedules:  applied in the listed order after every sample i with i % every_steps == 0
#             (Algorithm 1: fast before slow); each trains on samples 0..i and is used by the
#             controller from step i + 1 on.
#   sets:        parameters trained: [fast] = output layer, [slow] = hidden layers, [fast, slow] = all
#   every_steps: update period in control steps (t_f, t_s)
#   batch_size:  B; capped by the number of samples available
#   batch_mode:  latest (the newest B samples) | uniform (B samples drawn uniformly without replacement)
#   lr:          Adam learning rate (the paper's values; the reference code swapped fast/slow)
#   iterations:  Adam steps per update on the same batch
#   recent_fraction: (uniform only, optional, default 0) share of the batch that is the newest
#                samples; the rest is drawn uniformly without replacement from the older ones
#
# The T2S schedules deviate from the paper in three numbers, for every method that uses them and every
# condition (docs/learning_investigation.md): the fast update runs every 5 steps (paper: 10) with 20
# Adam iterations (paper: 10), and a quarter of the slow batch is the newest samples (paper: all
# uniform). The paper's schedule: t2s_fast {every_steps: 10, iterations: 10}, t2s_slow {recent_fraction: 0}.
# oracle:           the MPC model gets the true deterministic disturbance (and mass); no learning
# zero_output_init: zero the output layer so the initial residual is exactly 0 (the MPC starts as
#                   nominal). Not fixed by the paper; our choice.

schedule_templates:  # shared by several methods below (YAML anchors); not methods themselves
  t2s_fast: &t2s_fast {sets: [fast], every_steps: 5, batch_size: 32, batch_mode: latest, lr: 1.0e-2, iterations: 20}
  t2s_slow: &t2s_slow {sets: [slow], every_steps: 25, batch_size: 128, batch_mode: uniform, recent_fraction: 0.25, lr: 1.0e-3, iterations: 20}
  all_params: &all_params {sets: [fast, slow], every_steps: 25, batch_size: 32, batch_mode: latest, lr: 1.0e-3, iterations: 20}

methods:
  nominal:
    network: null
    schedules: []
    oracle: false
    zero_output_init: false
  neural:
    network: {hidden: [64, 64, 64], use_time: false, embed_dim: 32}
    schedules: [*all_params]
    oracle: false
    zero_output_init: true
  t2s_no_time:
    network: {hidden: [64, 64], use_time: false, embed_dim: 32}
    schedules: [*t2s_fast, *t2s_slow]
    oracle: false
    zero_output_init: true
  t2s_one_scale:
    network: {hidden: [64, 64], use_time: true, embed_dim: 32}
    schedules: [*all_params]
    oracle: false
    zero_output_init: true
  t2s:
    network: {hidden: [64, 64], use_time: true, embed_dim: 32}
    schedules: [*t2s_fast, *t2s_slow]
    oracle: false
    zero_output_init: true
  oracle:
    network: null
    schedules: []
    oracle: true
    zero_output_init: false
