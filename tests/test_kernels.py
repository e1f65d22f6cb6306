"""The hand-written C of the compiled MPC step (t2s_controller.kernels) against the CasADi graphs it
replaces (no ROS): the same numbers bit for bit, for several architectures, horizons and weights,
with missing inputs, and through the MPC's real QP-failure path."""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.model import NU, NX, PlantParams
from t2s_common.core.reference import Reference
from t2s_common.core.residual import NetworkSpec, casadi_residual_jac_map, time_embedding_batch
from t2s_controller.kernels import Condensing, condensing_source, network_source
from t2s_controller.mpc import (
    QP_SOLVED,
    STATUS_OK,
    STATUS_QP_FAILED,
    Mpc,
    MpcConfig,
    _compile_step_functions,
    qp_data_function,
    rollout_function,
)

PLANT = PlantParams()
T2S = NetworkSpec(hidden=(64, 64), use_time=True)


def _compiled_qp_data(config: MpcConfig, spec: NetworkSpec | None):
    """(graph, compiled) QP-data functions; the compiled one from the hand-written C."""
    residual = None if spec is None else casadi_residual_jac_map(spec, config.horizon_steps)
    graph = qp_data_function(config, PLANT, residual)
    functions, _, _, _ = _compile_step_functions(
        config, PLANT, [graph, rollout_function(config, PLANT, residual)], residual, spec)
    assert functions[0].name() == graph.name()
    return graph, functions[0]


def _inputs(config: MpcConfig, spec: NetworkSpec | None, rng: np.random.Generator) -> dict:
    n = config.horizon_steps
    x0 = rng.uniform(-0.5, 0.5, NX) + [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    args = {'x0': x0, 'xbar': (x0 + rng.uniform(-0.2, 0.2, (n + 1, NX))).T,
            'ubar': rng.uniform(PLANT.thrust_min_n, PLANT.thrust_max_n, (NU, n)),
            'p': np.vstack([rng.uniform(-1, 1, n), np.full(n, PLANT.mass_kg)]),
            'xref': rng.uniform(-1, 1, (NX, n + 1))}
    if spec is not None:
        args['psi'] = time_embedding_batch(2.0 + config.dt_s * np.arange(n), spec.embed_dim).T
        args['theta'] = rng.normal(0.0, 0.4, spec.n_params)
    return args


def _active_fraction(spec: NetworkSpec, args: dict, n: int) -> float:
    """Fraction of the first hidden layer's units active over the stages (numpy forward)."""
    z = np.vstack([args['xbar'][:, :n], args['ubar']] + ([args['psi']] if spec.use_time else []))
    n_in, h = spec.layer_dims[0]
    w = args['theta'][:n_in * h].reshape(h, n_in)
    b = args['theta'][n_in * h:n_in * h + h]
    return float(np.mean(w @ z + b[:, None] > 0))


CASES = [
    ('t2s', MpcConfig(), T2S),
    ('nominal', MpcConfig(), None),
    ('one-layer-no-time', MpcConfig(horizon_steps=7, horizon_s=0.7), NetworkSpec(hidden=(16,), use_time=False)),
    ('three-layers', MpcConfig(horizon_steps=12, q_diag=(3.0, 0.0, 2.0, 0.5, 0.0, 0.2), r_diag=(0.3, 0.05)),
     NetworkSpec(hidden=(12, 5, 9), use_time=True, embed_dim=4)),
]


@pytest.mark.parametrize('name, config, spec', CASES, ids=[c[0] for c in CASES])
def test_compiled_qp_data_equals_the_graph_bit_for_bit(name, config, spec):
    graph, compiled = _compiled_qp_data(config, spec)
    rng = np.random.default_rng(11)
    for trial in range(3):
        args = _inputs(config, spec, rng)
        if spec is not None:  # the kernel's skipping of inactive units is exercised
            assert 0.2 < _active_fraction(spec, args, config.horizon_steps) < 0.8
        want, got = graph(**args), compiled(**args)
        for key in graph.name_out():
            a, b = np.array(want[key]), np.array(got[key])
            assert a.shape == b.shape, key
            assert np.array_equal(a, b), (name, trial, key, np.abs(a - b).max())


def test_missing_inputs_read_as_zeros_like_the_graph():
    config = MpcConfig()
    graph, compiled = _compiled_qp_data(config, T2S)
    args = _inputs(config, T2S, np.random.default_rng(5))
    for drop in (('theta',), ('psi',), ('x0', 'xref')):
        part = {k: v for k, v in args.items() if k not in drop}
        want, got = graph(**part), compiled(**part)
        for key in graph.name_out():
            assert np.array_equal(np.array(want[key]), np.array(got[key])), (drop, key)


def test_sources_name_their_sizes_and_reject_bad_ones():
    src = network_source(T2S, 20)
    assert 'static const casadi_int t2s_net_in[3] = {40, 64, 64};' in src
    offsets, at = [], 0  # where each layer's weight matrix starts in theta (the learner's layout)
    for name, shape in T2S.param_layout():
        if name.endswith('.weight'):
            offsets.append(at)
        at += int(np.prod(shape))
    assert f'static const casadi_int t2s_net_off[3] = {{{", ".join(map(str, offsets))}}};' in src
    with pytest.raises(ValueError, match='n_stages'):
        network_source(T2S, 0)
    with pytest.raises(ValueError, match='sizes'):
        condensing_source(Condensing(n=5, q_diag=(1.0,) * 5, r_diag=(0.1, 0.1), u_min=(0.0, 0.0),
                                     u_max=(1.0, 1.0)))


def test_a_qp_the_plugin_cannot_solve_gives_its_status_and_the_next_solve_recovers():
    """The QP runs with error_on_fail: a failure raises inside the buffer call and is reported with
    the plugin's status (here: daqp given a negative definite Hessian)."""
    mpc = Mpc(MpcConfig(), PLANT, Reference('figure8', 20.0).horizon)
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    ok = mpc.solve(x, 0.0)
    assert ok.status == STATUS_OK and ok.qp_status == QP_SOLVED
    real = mpc._f_qp_data.trigger
    nv = mpc._du.size

    def negative_definite_hessian():
        real()
        mpc._qp_views['h'][:] = -np.eye(nv).ravel()

    mpc._f_qp_data.trigger = negative_definite_hessian
    bad = mpc.solve(x, 0.02)
    assert bad.status == STATUS_QP_FAILED
    assert bad.qp_status != QP_SOLVED and not bad.qp_status.startswith('exception')
    assert np.array_equal(bad.u, mpc.safe_command)
    assert not mpc.can_resolve
    mpc._f_qp_data.trigger = real
    again = mpc.solve(x, 0.04)
    assert again.status == STATUS_OK and again.qp_status == QP_SOLVED
