"""The stgp method: its trainer publishes the GP mean as the rbf network the MPC evaluates (no ROS)."""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.features import feature_map
from t2s_common.core.methods import load_method
from t2s_common.core.network_casadi import casadi_residual
from t2s_common.plants import get_plant
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_common.plants.planar_model import PlantParams, StateIdx, rk4_step
from t2s_learner.factory import make_learner
from t2s_learner.learner import LearnerConfig
from t2s_learner.stgp_learner import StgpLearner
from t2s_tools.experiments.reference_loop import run_episode

DT = 0.02
PLANT = PlantParams()


def _learner(plant: str = 'planar', seed: int = 0) -> StgpLearner:
    learner = make_learner(LearnerConfig(method=load_method('stgp', plant=plant), dt_s=DT, seed=seed),
                           get_plant(plant))
    assert isinstance(learner, StgpLearner)
    return learner


def _transitions(n: int, a_w: float = 0.3, seed: int = 0):
    """n planar transitions near hover under a constant horizontal wind acceleration a_w."""
    rng = np.random.default_rng(seed)
    lo = np.array([-1.0, -0.1, 0.5, -0.1, -0.2, -0.1])
    hi = np.array([1.0, 0.1, 1.5, 0.1, 0.2, 0.1])
    x = rng.uniform(lo, hi)
    out = []
    for i in range(n):
        u = PLANT.hover_thrust_n + rng.normal(0.0, 2e-3, size=2)
        x_next = rk4_step(x, u, DT, PLANT, a_w=a_w)
        out.append((x, u, x_next, i * DT))
        x = x_next if np.all(np.abs(x_next[[StateIdx.PHI, StateIdx.VPHI]]) < 1.0) else rng.uniform(lo, hi)
    return out


@pytest.mark.parametrize('plant', ['planar', 'quad3d'])
def test_method_is_an_rbf_network_of_the_plant(plant):
    method = load_method('stgp', plant=plant)
    spec, p = method.network, get_plant(plant)
    assert method.trainer == 'stgp'
    assert spec.features == 'rbf' and spec.hidden == (80,) and spec.length_scale == 1.5
    assert spec.feature_inputs == tuple(p.feature_inputs)
    learner = _learner(plant)
    assert learner.gp.config.n_outputs == len(p.residual_idx)
    assert learner.gp.config.temporal_length_scale_s == 5.0
    assert learner.gp.config.noise_variance == {'planar': 0.036, 'quad3d': 40.0}[plant]
    fast, slow = learner.initial_weight_sets()
    assert (fast.version, slow.version) == (0, 0)
    np.testing.assert_array_equal(fast.data, 0.0)


def test_published_weights_are_the_gp_mean_in_the_mpc_model():
    learner = _learner()
    data = _transitions(150)
    for i, (x, u, x_next, t) in enumerate(data):
        assert learner.add_transition(x, u, x_next, t) == i
        (upd,) = learner.update(i)
        assert [ws.set_name for ws in upd.weight_sets] == ['fast'] and upd.weight_sets[0].version == i + 1
        assert len(upd.variance) == 3 and all(0.0 < v <= 4.0 for v in upd.variance)
    assert learner.versions == {'fast': 150, 'slow': 0}
    theta = learner.flat_params()
    spec = learner.spec
    x = np.array([d[0] for d in data[-20:]])
    u = np.array([d[1] for d in data[-20:]])
    mean = learner.predict(x, u, 0.0)
    rows = np.hstack([x, u])
    alpha_t = theta[-spec.n_out * spec.hidden[0]:].reshape(spec.n_out, spec.hidden[0])
    np.testing.assert_allclose(feature_map(spec, theta, rows) @ alpha_t.T, mean, atol=1e-5)
    residual = casadi_residual(spec)
    for k in range(0, 20, 7):
        r = np.asarray(residual(x[k], u[k], np.zeros(spec.embed_dim), theta)).reshape(-1)
        np.testing.assert_allclose(r, mean[k], atol=1e-5)
    # It has learnt the wind: the horizontal residual is about a_w near the data.
    assert mean[:, 0].mean() == pytest.approx(0.3, abs=0.1)


def test_deterministic():
    a, b = _learner(seed=1), _learner(seed=1)
    for learner in (a, b):
        for i, tr in enumerate(_transitions(30)):
            learner.add_transition(*tr)
            learner.update(i)
    np.testing.assert_array_equal(a.flat_params(), b.flat_params())


def test_rejects_time_going_backwards():
    learner = _learner()
    x, u, x_next, _ = _transitions(1)[0]
    learner.add_transition(x, u, x_next, 1.0)
    with pytest.raises(ValueError):
        learner.add_transition(x, u, x_next, 0.5)


def test_stgp_flies_through_the_learner_the_gate_and_the_mpc():
    """stgp end to end in the planar reference loop: every update passes the safety gate and the
    MPC solves every step with the GP's weights."""
    method = load_method('stgp', plant='planar')
    run = run_episode(method, 'stabilization', make_disturbance_config('periodic', 'scaled'), 100,
                      duration_s=1.0, plant=get_plant('planar'))
    assert run.reason == 'duration_reached' and run.failed_solves == 0 and run.gate_refusals == 0
    assert run.updates == {'fast': 49, 'slow': 0} and np.isfinite(run.mean_error)
