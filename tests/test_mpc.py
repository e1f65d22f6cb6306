"""Real-time-iteration MPC core (t2s_controller.mpc), no ROS.

Closed loops here run the MPC against the ideal plant ``t2s_common.plants.planar_model.rk4_step`` (same
model as the MPC's), except the golden regression, which runs the ROS-free reference loop
(PyBullet plant) in a child process under ``t2s_tools.portable.PORTABLE_ENV`` (the same bits on
every x86-64 machine) and compares with ``tests/golden/closed_loop.json``.

Regenerate the golden file (only after a change that is *meant* to alter the closed loop, and say
so in the commit message)::

    .venv/bin/python tests/test_mpc.py --regenerate-golden
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.core.network import time_embedding_batch
from t2s_common.core.network_casadi import casadi_residual_jac_map
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_disturbance import Disturbance, DisturbanceConfig, make_disturbance_config
from t2s_common.plants.planar_model import NX, VEL_IDX, PlantParams, StateIdx, dynamics, rk4_step
from t2s_common.plants.planar_reference import Reference, tracking_error
from t2s_controller.mpc import STATUS_NONFINITE, STATUS_OK, STATUS_QP_FAILED, Mpc, MpcConfig, mpc_model
from t2s_tools.portable import PORTABLE_ENV, portable_env

PLANT = PlantParams()
MODEL = mpc_model(PlanarPlant(params=PLANT))
DT_S = 0.02  # control period of the closed loops (50 Hz)
GOLDEN = Path(__file__).resolve().parent / 'golden' / 'closed_loop.json'
GOLDEN_METHODS = ('nominal', 't2s', 'oracle')
GOLDEN_SETTINGS = {'task': 'stabilization', 'disturbance': 'periodic', 'protocol': 'scaled',
                   'seed': 42, 'duration_s': 2.0, 'n_commands': 5}


def stabilization() -> Reference:
    return Reference('stabilization', 20.0)


def nominal_mpc(config: MpcConfig | None = None, plant: PlantParams = PLANT) -> Mpc:
    return Mpc(config or MpcConfig(), mpc_model(PlanarPlant(params=plant)), stabilization().horizon)


def constant_stage_params(a_w: float, mass_kg: float = PLANT.mass_kg):
    """Oracle-style stage parameters: the same [a_w, mass] at every stage time."""
    return lambda tau: np.column_stack([np.full(len(tau), a_w), np.full(len(tau), mass_kg)])


def residual_mpc(config: MpcConfig | None = None, plant: PlantParams = PLANT):
    """MPC with the t2s network (time-embedded) as residual; all weights 0 until set."""
    config = config or MpcConfig()
    spec = load_method('t2s').network
    mpc = Mpc(config, mpc_model(PlanarPlant(params=plant)), stabilization().horizon,
              residual=casadi_residual_jac_map(spec, config.horizon_steps),
              embedding=lambda t: time_embedding_batch(t, spec.embed_dim),
              n_params=spec.n_params)
    return mpc, spec


def tensor_offsets(spec) -> dict[str, tuple[int, tuple[int, ...]]]:
    """{tensor name: (offset in theta, shape)}, from the spec's flat layout."""
    out, offset = {}, 0
    for name, shape in spec.param_layout():
        out[name] = (offset, shape)
        offset += math.prod(shape)
    return out


def constant_output_theta(spec, bias: np.ndarray) -> np.ndarray:
    """theta of a network whose output is exactly ``bias`` (3,): every weight 0, output bias = c."""
    theta = np.zeros(spec.n_params)
    offset, shape = tensor_offsets(spec)[f'layer{spec.n_layers}.bias']
    theta[offset:offset + shape[0]] = bias
    return theta


def closed_loop(mpc: Mpc, x0: np.ndarray, n_steps: int, a_w: float = 0.0):
    """Run ``mpc`` against the ideal RK4 plant with a constant disturbance; states, commands, results."""
    x = np.asarray(x0, dtype=float)
    states, commands, results = [x], [], []
    for k in range(n_steps):
        res = mpc.solve(x, k * DT_S)
        results.append(res)
        commands.append(res.u)
        x = rk4_step(x, res.u, DT_S, PLANT, a_w=a_w)
        states.append(x)
    return np.array(states), np.array(commands), results


# ------------------------------------------------------------------------------ configuration
@pytest.mark.parametrize('kwargs, field', [
    ({'horizon_steps': 0}, 'horizon_steps'),
    ({'horizon_steps': -3}, 'horizon_steps'),
    ({'horizon_s': 0.0}, 'horizon_s'),
    ({'horizon_s': -1.0}, 'horizon_s'),
    ({'horizon_s': math.nan}, 'horizon_s'),
    ({'q_diag': ()}, 'q_diag'),
    ({'q_diag': (1.0, 1.0, 1.0, 1.0, 1.0, -0.1)}, 'q_diag'),
    ({'r_diag': ()}, 'r_diag'),
    ({'r_diag': (0.1, 0.0)}, 'r_diag'),
    ({'r_diag': (0.1, -0.1)}, 'r_diag'),
    ({'control_period_s': 0.0}, 'control_period_s'),
    ({'init_iterations': 0}, 'init_iterations'),
])
def test_config_rejects_invalid_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MpcConfig(**kwargs)


@pytest.mark.parametrize('kwargs', [{'q_diag': (math.nan,) * NX}, {'r_diag': (math.nan, math.nan)}])
def test_config_rejects_nan_weights(kwargs):
    with pytest.raises(ValueError):
        MpcConfig(**kwargs)


def test_config_defaults_are_the_spec():
    cfg = MpcConfig()
    assert (cfg.horizon_steps, cfg.horizon_s) == (20, 1.0)
    assert cfg.dt_s == pytest.approx(0.05)
    assert cfg.q_diag == (5.0, 0.1, 5.0, 0.1, 0.1, 0.1)
    assert cfg.r_diag == (0.1, 0.1)


# ------------------------------------------------------------------------------ closed loops
def test_nominal_mpc_stabilises_the_ideal_plant():
    x0 = np.array([0.4, 0.0, 0.6, 0.0, 0.15, 0.0])       # 0.57 m off the hover point, pitched
    states, _, results = closed_loop(nominal_mpc(), x0, n_steps=150)  # 3 s
    assert all(r.status == STATUS_OK for r in results)
    err = tracking_error(states, stabilization().states(np.arange(len(states)) * DT_S))
    assert err[0] > 0.5
    assert err[-1] < 5e-3
    assert np.all(err[100:] < 0.03)                       # settled within 2 s and stays there
    assert np.all(np.abs(states[-1][[StateIdx.VX, StateIdx.VZ, StateIdx.PHI]]) < 5e-3)


def test_commands_respect_the_thrust_bounds_from_a_saturating_state():
    x0 = np.array([-1.0, 0.5, 3.0, 1.0, -0.5, 2.0])      # high, climbing and spinning
    states, commands, results = closed_loop(nominal_mpc(), x0, n_steps=150)
    assert all(r.status == STATUS_OK for r in results)
    lo, hi = PLANT.thrust_min_n, PLANT.thrust_max_n
    # The test means something only if the bounds were active.
    assert np.any(np.isclose(commands, lo, rtol=0, atol=1e-9))
    assert np.any(np.isclose(commands, hi, rtol=0, atol=1e-9))
    assert np.all(commands >= lo) and np.all(commands <= hi)
    plans = np.array([r.u_plan for r in results])         # the whole planned horizon, too
    assert np.all(plans >= lo) and np.all(plans <= hi)
    assert tracking_error(states[-1], np.array([0.0, 1.0]))[0] < 0.05   # and it still recovers


def test_nan_state_gives_the_safe_hover_command_and_the_next_step_starts_cold():
    mpc = nominal_mpc()
    x = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])
    for k in range(5):
        assert mpc.solve(x, k * DT_S).status == STATUS_OK
    bad = x.copy()
    bad[StateIdx.VZ] = np.nan
    res = mpc.solve(bad, 5 * DT_S)
    assert res.status == STATUS_NONFINITE
    assert res.status != STATUS_OK
    hover = PLANT.mass_kg * PLANT.gravity_mps2 / 2.0
    np.testing.assert_allclose(res.u, [hover, hover], rtol=1e-12)
    np.testing.assert_array_equal(res.u, mpc.safe_command)
    assert np.all(np.isnan(res.x_pred))
    # The failure dropped the warm start: the next solve equals a fresh MPC's cold start.
    after = mpc.solve(x, 6 * DT_S)
    fresh = nominal_mpc().solve(x, 6 * DT_S)
    assert after.status == STATUS_OK
    np.testing.assert_array_equal(after.u, fresh.u)


class _FailingQp:
    """Stands in for the CasADi conic solver: every call fails (or raises)."""

    def __init__(self, raise_error: bool = False) -> None:
        self.calls = 0
        self.raise_error = raise_error

    def __call__(self, **kwargs):
        self.calls += 1
        if self.raise_error:
            raise RuntimeError('forced plugin error')
        return {'x': ca.DM.zeros(kwargs['g'].shape[0], 1)}

    def stats(self):
        return {'success': False, 'return_status': 'forced_failure'}


@pytest.mark.parametrize('raise_error', [False, True])
def test_forced_qp_failure_is_reported_with_the_safe_command(raise_error):
    mpc = nominal_mpc()
    x = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])
    real_qp = mpc._qp
    fake = _FailingQp(raise_error)
    mpc._qp = fake
    res = mpc.solve(x, 0.0)
    assert fake.calls >= 1
    assert res.status == STATUS_QP_FAILED
    assert ('forced plugin error' if raise_error else 'forced_failure') in res.qp_status
    np.testing.assert_array_equal(res.u, mpc.safe_command)
    mpc._qp = real_qp
    assert mpc.solve(x, DT_S).status == STATUS_OK


def test_oracle_beats_nominal_under_a_constant_disturbance():
    a_w = 0.5  # m/s^2 along x, unknown to the nominal model
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])        # start at the hover point
    oracle = Mpc(MpcConfig(), MODEL, stabilization().horizon,
                 stage_params=constant_stage_params(a_w))
    errors = {}
    for name, mpc in (('nominal', nominal_mpc()), ('oracle', oracle)):
        states, _, results = closed_loop(mpc, x0, n_steps=100, a_w=a_w)
        assert all(r.status == STATUS_OK for r in results)
        errors[name] = tracking_error(states, np.tile([0.0, 1.0], (len(states), 1)))
    assert errors['nominal'][-20:].mean() > 0.02           # the nominal model keeps an offset
    assert errors['oracle'].mean() < 0.5 * errors['nominal'].mean()
    assert errors['oracle'][-20:].mean() < 0.2 * errors['nominal'][-20:].mean()


# ------------------------------------------------------------------------------ residual
def test_set_weights_rejects_bad_input_and_never_rebuilds():
    mpc, spec = residual_mpc()
    assert mpc.n_params == spec.n_params == 6979
    functions = {name: value for name, value in vars(mpc).items()
                 if isinstance(value, ca.Function)}
    assert len(functions) >= 3 and any(f is mpc._qp for f in functions.values())
    x = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])
    u_zero = mpc.solve(x, 0.0).u
    mpc.reset()

    before = mpc.weights()
    bad_calls = [
        (np.zeros(spec.n_params + 1), 0),                 # one too many
        (np.zeros(10), spec.n_params - 5),                # overflows at the end
        (np.zeros(3), -1),                                # negative start
        (np.full(spec.n_params, np.nan), 0),
        (np.array([0.0, np.inf, 0.0]), 100),
    ]
    for theta, start in bad_calls:
        with pytest.raises(ValueError):
            mpc.set_weights(theta, start=start)
        np.testing.assert_array_equal(mpc.weights(), before)

    theta = constant_output_theta(spec, np.array([0.3, 0.0, 0.0]))
    mpc.set_weights(theta)
    np.testing.assert_array_equal(mpc.weights(), theta)
    mpc.set_weights(np.array([0.25]), start=int(np.flatnonzero(theta)[0]))   # a slice only
    assert mpc.weights()[np.flatnonzero(theta)[0]] == 0.25
    # Numbers only: every compiled function (QP, linearisation, residual) is the same object.
    after = {name: value for name, value in vars(mpc).items() if isinstance(value, ca.Function)}
    assert after.keys() == functions.keys()
    assert all(after[name] is functions[name] for name in functions)
    # ... and the new weights are used by the next solve.
    assert not np.allclose(mpc.solve(x, 0.0).u, u_zero, rtol=0, atol=1e-6)


def test_set_weights_without_a_residual_raises():
    with pytest.raises(ValueError, match='no residual'):
        nominal_mpc().set_weights(np.zeros(3))


def _compare_plans(mpc_a: Mpc, mpc_b: Mpc, x0: np.ndarray, a_w: float, n_steps: int = 8,
                   atol: float = 1e-10) -> None:
    """Drive both MPCs from the same states (plant driven by ``mpc_a``) and compare their plans."""
    x = np.asarray(x0, dtype=float)
    for k in range(n_steps):
        ra, rb = mpc_a.solve(x, k * DT_S), mpc_b.solve(x, k * DT_S)
        assert ra.status == STATUS_OK and rb.status == STATUS_OK
        np.testing.assert_allclose(ra.u_plan, rb.u_plan, rtol=0, atol=atol)
        np.testing.assert_allclose(ra.x_pred, rb.x_pred, rtol=0, atol=atol)
        x = rk4_step(x, ra.u, DT_S, PLANT, a_w=a_w)


def test_constant_residual_on_ddx_plans_like_the_oracle_with_that_disturbance():
    c = 0.4  # m/s^2
    mpc, spec = residual_mpc()
    mpc.set_weights(constant_output_theta(spec, np.array([c, 0.0, 0.0])))
    oracle = Mpc(MpcConfig(), MODEL, stabilization().horizon, stage_params=constant_stage_params(c))
    x0 = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    _compare_plans(mpc, oracle, x0, a_w=c)
    # ... and it is not the nominal plan (the residual does act).
    plan_nominal = nominal_mpc().solve(x0, 0.0).u_plan
    mpc.reset()
    assert np.max(np.abs(mpc.solve(x0, 0.0).u_plan - plan_nominal)) > 1e-3


def test_constant_residual_on_ddz_plans_like_a_model_with_less_gravity():
    c = 0.5  # m/s^2: ddz = cos(phi) T / m - g + c  ==  the model with gravity g - c
    # The two cold starts begin from different hover thrusts (m g / 2 vs m (g - c) / 2): iterate
    # the cold start to convergence so that both RTI sequences start from the same solution.
    config = MpcConfig(init_iterations=60)
    mpc, spec = residual_mpc(config)
    mpc.set_weights(constant_output_theta(spec, np.array([0.0, c, 0.0])))
    lighter = nominal_mpc(config, plant=PlantParams(gravity_mps2=PLANT.gravity_mps2 - c))
    _compare_plans(mpc, lighter, np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0]), a_w=0.0, atol=1e-9)


def test_residual_enters_every_rk4_stage_on_the_accelerations():
    """With enough Gauss-Newton iterations the predicted trajectory is the model's rollout of the
    plan: an RK4 of the nominal dynamics plus the constant residual on [ddx, ddz, ddphi]."""
    c = np.array([0.3, -0.4, 5.0])
    mpc, spec = residual_mpc(MpcConfig(init_iterations=30))
    mpc.set_weights(constant_output_theta(spec, c))
    x0 = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    res = mpc.solve(x0, 0.0)
    assert res.status == STATUS_OK

    def f(x, u):
        xdot = dynamics(x, u, PLANT)
        xdot[list(VEL_IDX)] += c
        return xdot

    h = mpc.config.dt_s
    x = x0.copy()
    rollout = [x]
    for u in res.u_plan:
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        rollout.append(x)
    np.testing.assert_allclose(res.x_pred, np.array(rollout), rtol=0, atol=1e-8)
    # The comparison is sensitive: the nominal rollout of the same plan is far off.
    x = x0.copy()
    for u in res.u_plan:
        x = rk4_step(x, u, h, PLANT)
    assert np.max(np.abs(x - rollout[-1])) > 0.1


def test_time_embedded_residual_uses_each_stage_time_like_the_oracle():
    """A network whose output is a sin(pi t) on ddx (through psi_1 = sin(omega_1 t), omega_1 = pi)
    plans like the oracle with the periodic disturbance a sin(2 pi t / 2 s): the residual of stage k
    is evaluated at its own time tau_k = t + k dt."""
    a = 0.6
    mpc, spec = residual_mpc()
    off = tensor_offsets(spec)
    theta = np.zeros(spec.n_params)
    shift = 2.0  # psi_1 + 2 > 0, so both ReLUs pass it through
    w1, (_, n_in) = off['layer1.weight'][0], off['layer1.weight'][1]
    theta[w1 + 0 * n_in + spec.n_xu] = 1.0               # hidden1[0] = psi_1 + shift
    theta[off['layer1.bias'][0] + 0] = shift
    w2, (_, h1_width) = off['layer2.weight'][0], off['layer2.weight'][1]
    theta[w2 + 0 * h1_width + 0] = 1.0                   # hidden2[0] = hidden1[0]
    w3, (_, h2_width) = off['layer3.weight'][0], off['layer3.weight'][1]
    theta[w3 + 0 * h2_width + 0] = a                     # ddx = a (psi_1 + shift) - a shift
    theta[off['layer3.bias'][0] + 0] = -a * shift
    mpc.set_weights(theta)
    truth = Disturbance(DisturbanceConfig(kind='periodic', amplitude=a, period_s=2.0),
                        np.random.default_rng(0))
    oracle = Mpc(MpcConfig(), MODEL, stabilization().horizon,
                 stage_params=lambda tau: np.column_stack(
                     [truth.deterministic_array(tau), np.full(len(tau), PLANT.mass_kg)]))
    x = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    for k in range(8):
        t = 0.37 + k * DT_S                               # off the sine's zeros
        ra, rb = mpc.solve(x, t), oracle.solve(x, t)
        np.testing.assert_allclose(ra.u_plan, rb.u_plan, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ra.x_pred, rb.x_pred, rtol=0, atol=1e-9)
        x = rk4_step(x, ra.u, DT_S, PLANT, a_w=truth.deterministic(t))
    # A residual frozen at the first stage's time would plan differently.
    frozen = Mpc(MpcConfig(), MODEL, stabilization().horizon,
                 stage_params=lambda tau: np.column_stack(
                     [np.full(len(tau), truth.deterministic(tau[0])), np.full(len(tau), PLANT.mass_kg)]))
    mpc.reset()
    oracle.reset()
    x0 = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    assert np.max(np.abs(mpc.solve(x0, 0.37).u_plan - frozen.solve(x0, 0.37).u_plan)) > 1e-4


# ------------------------------------------------------------------------------ golden regression
def _golden_here() -> dict:
    """The golden figures computed in this process, with the CPU paths its libraries took."""
    # Only the golden child process needs torch and the reference loop (its PyBullet plant).
    import torch
    from numpy._core._multiarray_umath import __cpu_features__

    from t2s_tools.experiments.reference_loop import run_episode
    s = GOLDEN_SETTINGS
    out = {}
    for name in GOLDEN_METHODS:
        result = run_episode(load_method(name), s['task'],
                             make_disturbance_config(s['disturbance'], s['protocol']),
                             seed=s['seed'], duration_s=s['duration_s'])
        out[name] = {'mean_error': float(result.mean_error),
                     'first_commands': result.commands[:s['n_commands']].tolist(),
                     'steps': int(result.commands.shape[0]),
                     'updates': dict(result.updates)}
    numerics = {'torch_cpu_capability': torch.backends.cpu.get_cpu_capability(),
                'numpy_x86_v3': bool(__cpu_features__.get('X86_V3', False)),
                'numpy_x86_v4': bool(__cpu_features__.get('X86_V4', False))}
    return {'results': out, 'numerics': numerics}


def compute_golden() -> dict:
    """The closed-loop figures stored in tests/golden/closed_loop.json (ROS-free reference loop),
    computed in a child process under ``t2s_tools.portable.PORTABLE_ENV``: the same bits on every
    x86-64 machine (in this process the CPU's own kernels would change the last bits, and the
    learner amplifies them: 0.8 % in t2s's mean error between an AVX2 and an AVX-512 machine).
    Returns ``{'results': {method: figures}, 'numerics': the child's CPU paths}``."""
    proc = subprocess.run([sys.executable, __file__, '--print-golden'], env=portable_env(),
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f'golden child failed ({proc.returncode}):\n{proc.stderr[-3000:]}')
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope='module')
def golden_now() -> dict:
    return compute_golden()


@pytest.mark.nodes   # starts a process
def test_golden_runs_on_the_portable_cpu_paths(golden_now):
    """The child really ran torch's and NumPy's baseline kernels (an ignored variable would show)."""
    assert golden_now['numerics'] == {'torch_cpu_capability': 'DEFAULT',
                                      'numpy_x86_v3': False, 'numpy_x86_v4': False}


@pytest.mark.nodes   # starts a process
@pytest.mark.parametrize('method', GOLDEN_METHODS)
def test_golden_closed_loop(method, golden_now):
    # Regenerate: .venv/bin/python tests/test_mpc.py --regenerate-golden (see the module docstring).
    stored = json.loads(GOLDEN.read_text())
    assert stored['settings'] == GOLDEN_SETTINGS
    want, got = stored['results'][method], golden_now['results'][method]
    assert got['steps'] == want['steps'] == 100
    assert got['updates'] == want['updates']
    np.testing.assert_allclose(got['mean_error'], want['mean_error'], rtol=1e-9, atol=0)
    np.testing.assert_allclose(got['first_commands'], want['first_commands'], rtol=1e-9, atol=0)


@pytest.mark.nodes   # starts a process
def test_golden_methods_differ(golden_now):
    """The stored regression distinguishes the methods (so a mix-up of methods would show)."""
    errs = [golden_now['results'][m]['mean_error'] for m in GOLDEN_METHODS]
    assert len(set(errs)) == len(errs)
    assert golden_now['results']['t2s']['updates'] == {'fast': 20, 'slow': 4}   # t_f = 5


@pytest.mark.nodes   # starts a process
def test_the_portable_environment_is_printed_for_the_shell():
    """``env $(python -m t2s_tools.portable) command`` gets exactly PORTABLE_ENV."""
    out = subprocess.run([sys.executable, '-m', 't2s_tools.portable'], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    assert dict(line.split('=', 1) for line in out.splitlines()) == PORTABLE_ENV
    assert all(' ' not in v for v in PORTABLE_ENV.values())   # one word each for $(...)


def _write_golden() -> None:
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    doc = {'comment': 'Closed-loop regression of tests/test_mpc.py::test_golden_closed_loop: '
                      't2s_tools.experiments.reference_loop.run_episode per method with these settings, '
                      'computed under t2s_tools.portable.PORTABLE_ENV (the same on every x86-64 '
                      'machine). Regenerate with: .venv/bin/python tests/test_mpc.py '
                      '--regenerate-golden',
           'settings': GOLDEN_SETTINGS, 'results': compute_golden()['results']}
    GOLDEN.write_text(json.dumps(doc, indent=2) + '\n')
    print(f'wrote {GOLDEN}')


if __name__ == '__main__':
    if sys.argv[1:] == ['--regenerate-golden']:
        _write_golden()
    elif sys.argv[1:] == ['--print-golden']:
        print(json.dumps(_golden_here()))
    else:
        print(__doc__)
        raise SystemExit(2)


# ------------------------------------------------------------------------------ re-solve
def test_resolve_needs_a_successful_solve_and_nothing_since_reset():
    mpc, spec = residual_mpc()
    assert not mpc.can_resolve and mpc.resolve() is None
    x0 = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    mpc.solve(x0, 0.0)
    assert mpc.can_resolve
    mpc.reset()
    assert mpc.resolve() is None
    assert mpc.solve(np.full(NX, np.nan), 0.0).status == STATUS_NONFINITE
    assert mpc.resolve() is None  # a failed solve has nothing to re-solve


def test_resolve_with_new_weights_moves_the_plan_to_the_new_model():
    """Solve with weights A, then weights B arrive: re-solving the same state brings the command
    towards the plan of B (what a converged solve with B gives), and the next solve warm-starts
    from the re-solved plan, exactly like a Gauss-Newton iteration more."""
    c = 0.4
    x0 = np.array([0.3, 0.1, 0.8, 0.0, 0.1, 0.0])
    config = MpcConfig(init_iterations=30)
    mpc, spec = residual_mpc(config)
    first = mpc.solve(x0, 0.0)                       # weights A: zero residual
    theta_b = constant_output_theta(spec, np.array([c, 0.0, 0.0]))
    mpc.set_weights(theta_b)
    again = mpc.resolve()
    assert again.status == STATUS_OK
    target, _ = residual_mpc(config)
    target.set_weights(theta_b)
    u_b = target.solve(x0, 0.0).u                    # converged with B from a cold start
    gap = np.linalg.norm(first.u - u_b)
    assert gap > 1e-3                                # the new model does ask for another command
    assert np.linalg.norm(again.u - u_b) < 0.7 * gap
    # Re-solving on (no new weights: Gauss-Newton iterations on one problem) converges to B's plan.
    for _ in range(20):
        same = mpc.resolve()
    assert np.linalg.norm(same.u - u_b) < 1e-6
    # The next solve continues from the last re-solve: equal to a twin that was re-solved as often.
    twin, _ = residual_mpc(config)
    twin.solve(x0, 0.0)
    twin.set_weights(theta_b)
    for _ in range(21):
        twin.resolve()
    x1 = rk4_step(x0, same.u, DT_S, PLANT)
    np.testing.assert_array_equal(mpc.solve(x1, DT_S).u, twin.solve(x1, DT_S).u)
