# Method parameter sets of the T2S-MPC stack (docs/design.md, "The methods"). Loaded by
# t2s_common.core.methods.load_method(name, overrides); every value can be overridden there.
#
# network:    null (no residual) or {hidden: [widths], use_time: bool, embed_dim: d}
#             input [x(nx), u(nu), psi(d) if use_time] -> ReLU hidden layers -> linear outputs, one
#             per residual index of the plant (planar: x(6), u(2), 3 outputs; quad3d: x(13), u(4), 6)
#   features:     (optional, default mlp) mlp | rff | rbf. rff and rbf: one fixed hidden layer of
#                 hidden[0] features of the plant's feature inputs (normalised like the learner's
#                 inputs), no time, a linear output layer without bias (the fast set); rff:
#                 sqrt(2/D) cos(w.z + b), w ~ N(0, I/l^2), b ~ U(0, 2 pi); rbf: exp(-|z - c|^2/(2 l^2))
#   length_scale: (optional, default 1) l of the features, in normalised input units
# schedules:  applied in the listed order after every sample i with i % every_steps == 0
#             (Algorithm 1: fast before slow); each trains on samples 0..i and is used by the
#             controller from step i + 1 on.
#   sets:        parameters trained: [fast] = output layer, [slow] = hidden layers, [fast, slow] = all
#   every_steps: update period in control steps (t_f, t_s)
#   batch_size:  B; capped by the number of samples available
#   batch_mode:  latest (the newest B samples) | uniform (B samples drawn uniformly without replacement)
#   lr:          Adam learning rate (the paper's values; the reference code swapped fast/slow)
#   iterations:  optimizer steps per update on the same batch
#   optimizer:   (optional, default adam) adam | sgd (plain gradient steps theta -= lr * grad of the
#                loss: the sum over outputs of the squared errors, averaged over the batch)
#   recent_fraction: (uniform only, optional, default 0) share of the batch that is the newest
#                samples; the rest is drawn uniformly without replacement from the older ones
#   fifo_size, reservoir_size: (fifo_reservoir only) the batch is drawn half from the newest
#                fifo_size samples and half from a reservoir of reservoir_size older samples (every
#                sample that left the FIFO equally likely to be in it: reservoir sampling)
#
# The T2S schedules deviate from the paper in three numbers, for every method that uses them and every
# condition (docs/learning_investigation.md): the fast update runs every 5 steps (paper: 10) with 20
# Adam iterations (paper: 10), and a quarter of the slow batch is the newest samples (paper: all
# uniform). The paper's schedule: t2s_fast {every_steps: 10, iterations: 10}, t2s_slow {recent_fraction: 0}.
# oracle:           the MPC model gets the true deterministic disturbance (and mass); no learning
# estimated_disturbance: (optional, default false) the MPC model holds the estimator's disturbance
#                   estimate over its horizon, as the oracle holds the measured one (the quad3d
#                   estimator's acceleration disturbances as a wrench); needs the estimator
# zero_output_init: zero the output layer so the initial residual is exactly 0 (the MPC starts as
#                   nominal). Not fixed by the paper; our choice.
# jacobian_penalty, input_jacobian_penalty: (optional, default 0) weights of the learner's penalty
#                   on the residual's steepness, mean |dr/dx|^2 and |dr/du|^2 (raw units), in every
#                   update's loss (docs/performance.md, "Conditioning of the learned 3D MPC").
# trainer:          (optional, default gradient) gradient (the schedules' optimizer steps) | stgp (a
#                   sparse GP of the residual on the rbf network's centres, Kalman-updated every
#                   sample; its posterior mean is the published output layer, t2s_learner/stgp.py)
# gp:               (stgp only) temporal_length_scale_s, output_variances (one per residual output),
#                   noise_variance, sobol_seed, input_low, input_high, jitter (t2s_learner.stgp.StgpConfig)
# target:           (optional, default rk4) the learner's residual target: rk4 (the one-step
#                   prediction error of the nominal RK4 step with the applied command, divided by
#                   the step) | finite_difference

schedule_templates:  # shared by several methods below (YAML anchors); not methods themselves
  t2s_fast: &t2s_fast {sets: [fast], every_steps: 5, batch_size: 32, batch_mode: latest, lr: 1.0e-2, iterations: 20}
  t2s_slow: &t2s_slow {sets: [slow], every_steps: 25, batch_size: 128, batch_mode: uniform, recent_fraction: 0.25, lr: 1.0e-3, iterations: 20}
  all_params: &all_params {sets: [fast, slow], every_steps: 25, batch_size: 32, batch_mode: latest, lr: 1.0e-3, iterations: 20}
  quad3d_fast: &quad3d_fast {sets: [fast], every_steps: 2, batch_size: 4, batch_mode: latest, lr: 1.0e-3, iterations: 5}
  quad3d_slow: &quad3d_slow {sets: [slow], every_steps: 50, batch_size: 64, batch_mode: fifo_reservoir, fifo_size: 50, reservoir_size: 50, lr: 1.0e-3, iterations: 20}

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
  dob:   # offset-free MPC on a disturbance observer: the oracle's model fed the estimate
    network: null
    schedules: []
    oracle: false
    zero_output_init: false
    estimated_disturbance: true
  ssi:   # residual = alpha . phi(z) on 50 fixed random Fourier features, one gradient step per sample
    network: {features: rff, hidden: [50], length_scale: 1.0, use_time: false}
    # alpha <- alpha - 2 eta e phi^T, eta = 0.5 (the tuning screen's), e = the newest sample's one-step
    # prediction error
    schedules: [{sets: [fast], every_steps: 1, batch_size: 1, batch_mode: latest, lr: 0.5, iterations: 1, optimizer: sgd}]
    oracle: false
    zero_output_init: true
    target: rk4
  stgp:  # residual = the posterior mean of a sparse GP on 80 RBF centres, Kalman-updated every sample
    network: {features: rbf, hidden: [80], length_scale: 1.5, use_time: false}
    trainer: stgp
    # output variances: translational outputs 1, angular 4 (planar: vx, vz, vphi)
    # noise variance: the tuning screen's (docs/design.md)
    gp: {temporal_length_scale_s: 5.0, output_variances: [1.0, 1.0, 4.0], noise_variance: 0.036, sobol_seed: 0}
    # when the fast set (alpha) is published; the stgp trainer takes no optimizer steps (lr unused)
    schedules: [{sets: [fast], every_steps: 1, batch_size: 1, batch_mode: latest, lr: 1.0, iterations: 1}]
    oracle: false
    zero_output_init: true
    target: rk4

# Per-plant layers over the methods above (load_method(name, plant=...)), in the format of
# load_method's overrides; the network's input and output sizes always come from the plant.
# planar: none (the methods above are its configuration; ssi's step and stgp's noise variance
# chosen by the planar tuning screen, docs/design.md). quad3d: the two-timescale schedule of the
# authors' published 3D follow-up - fast every 2 steps on the 4 newest samples (5 Adam steps),
# slow every 50 steps on 64 samples, half from a FIFO of the 50 newest and half from a reservoir
# of 50 older ones (20 Adam steps), learning rate 1e-3 for both - and a time embedding of 16
# features. Every learned method's schedule, ssi's step, stgp's noise variance and dob's
# estimator were chosen by one tuning screen with the same budget for each (docs/quad3d.md, "The
# tuning screen"); the Jacobian penalties by an earlier screen of the same budget ("The Jacobian
# penalty"): without them the residual turns the MPC's linearisation unstable within seconds.
plant_overrides:
  quad3d:
    neural:
      jacobian_penalty: 10.0
      input_jacobian_penalty: 1.0e-2
    t2s_no_time:
      schedules: [*quad3d_fast, *quad3d_slow]
      jacobian_penalty: 10.0
      input_jacobian_penalty: 1.0e-2
    t2s_one_scale:
      network: {embed_dim: 16}
      jacobian_penalty: 100.0
      input_jacobian_penalty: 1.0e-1
    t2s:
      network: {embed_dim: 16}
      schedules: [*quad3d_fast, *quad3d_slow]
      jacobian_penalty: 100.0
      input_jacobian_penalty: 1.0e-1
    ssi:
      schedules: {fast: {lr: 0.05}}
      jacobian_penalty: 1.0
      input_jacobian_penalty: 1.0e-3
    stgp:
      gp: {output_variances: [1.0, 1.0, 1.0, 4.0, 4.0, 4.0], noise_variance: 40.0}
