"""Residual network: PyTorch and CasADi agree, Jacobians, layout helpers (no ROS)."""
from __future__ import annotations

import copy

import casadi as ca
import numpy as np
import pytest
import torch

from t2s_common.core.methods import load_method
from t2s_common.core.network import NetworkSpec, network_input, time_embedding, time_embedding_batch
from t2s_common.core.network_casadi import (
    casadi_residual,
    casadi_residual_jac,
    casadi_residual_jac_map,
    casadi_time_embedding,
)
from t2s_common.core.network_torch import flatten_params, load_flat_params, make_torch_module
from t2s_common.core.weights import (
    WeightSet,
    encode_header,
    insert_weight_set,
    parse_header,
    parse_tensor_label,
    validate_weight_set,
)
from t2s_common.plants.planar_model import NU, NX, VEL_IDX

#: The planar network sizes, the default plant's.
PLANAR_SIZES = {'n_out': len(VEL_IDX), 'nx': NX, 'nu': NU}
LEARNING_METHODS = ('neural', 't2s_no_time', 't2s_one_scale', 't2s')
KINDS = ('SX', 'MX')


def _spec(method: str) -> NetworkSpec:
    spec = load_method(method).network
    assert spec is not None
    return spec


def _random_net(spec: NetworkSpec, seed: int) -> torch.nn.Module:
    """A network with PyTorch's default random init (all layers non-zero, outputs O(0.1-1))."""
    return make_torch_module(spec, zero_output=False, generator=torch.Generator().manual_seed(seed))


def _random_inputs(spec: NetworkSpec, rng: np.random.Generator, n: int):
    """float32-representable x (n,6), u (n,2), t (n,) in the flight envelope, and psi (n, d)."""
    x = rng.uniform([-1.5, -1, 0, -1, -0.5, -2], [1.5, 1, 2, 1, 0.5, 2], size=(n, 6))
    u = rng.uniform(0.05, 0.3, size=(n, 2))
    t = rng.uniform(0.0, 20.0, size=n)
    x, u, t = (a.astype(np.float32).astype(float) for a in (x, u, t))
    return x, u, t, time_embedding_batch(t, spec.embed_dim)


def test_t2s_parameter_count_and_layout():
    spec = NetworkSpec(hidden=(64, 64), use_time=True, **PLANAR_SIZES)
    assert spec.input_dim == 40
    assert spec.n_params == 6979
    assert spec.layer_dims == [(40, 64), (64, 64), (64, 3)]
    assert spec.param_layout() == [
        ('layer1.weight', (64, 40)), ('layer1.bias', (64,)), ('layer2.weight', (64, 64)),
        ('layer2.bias', (64,)), ('layer3.weight', (3, 64)), ('layer3.bias', (3,))]
    assert spec.fast_names() == ['layer3.weight', 'layer3.bias']
    assert spec.slow_names() == ['layer1.weight', 'layer1.bias', 'layer2.weight', 'layer2.bias']
    assert spec.set_slices() == {'slow': slice(0, 6784), 'fast': slice(6784, 6979)}
    assert NetworkSpec(hidden=(64, 64), use_time=False, **PLANAR_SIZES).input_dim == 8
    assert NetworkSpec(hidden=[64, 64], use_time=True, **PLANAR_SIZES) == spec  # lists from YAML become tuples


def test_arch_hash_is_stable_and_distinguishes_networks():
    spec = NetworkSpec((64, 64), True, **PLANAR_SIZES)
    assert spec.arch_hash() == NetworkSpec((64, 64), True, **PLANAR_SIZES).arch_hash()
    assert len(spec.arch_hash()) == 12 and int(spec.arch_hash(), 16) >= 0
    others = [NetworkSpec((64, 64), False, **PLANAR_SIZES),
              NetworkSpec((64, 64, 64), False, **PLANAR_SIZES),
              NetworkSpec((64, 64), True, 16, **PLANAR_SIZES),
              NetworkSpec((32, 64), True, **PLANAR_SIZES)]
    assert len({spec.arch_hash(), *(o.arch_hash() for o in others)}) == 1 + len(others)


def test_time_embedding_formula_and_vectorised_and_casadi():
    t = 1.37
    psi = time_embedding(t, 32)
    omega = np.pi / np.arange(1, 17)
    assert psi.shape == (32,)
    np.testing.assert_allclose(psi[:16], np.sin(omega * t), atol=0, rtol=0)
    np.testing.assert_allclose(psi[16:], np.cos(omega * t), atol=0, rtol=0)
    ts = np.array([0.0, 0.02, 7.5, 19.98])
    batch = time_embedding_batch(ts, 32)
    assert batch.shape == (4, 32)
    for k, tk in enumerate(ts):
        np.testing.assert_array_equal(batch[k], time_embedding(tk, 32))
    tsym = ca.SX.sym('t')
    f = ca.Function('psi', [tsym], [casadi_time_embedding(tsym, 32)])
    np.testing.assert_allclose(np.array(f(t)).ravel(), psi, atol=1e-15)
    np.testing.assert_array_equal(time_embedding(0.0, 4), [0, 0, 1, 1])


@pytest.mark.parametrize('kind', KINDS)
@pytest.mark.parametrize('method', LEARNING_METHODS)
def test_torch_and_casadi_give_the_same_residual(method, kind):
    spec = _spec(method)
    rng = np.random.default_rng(1)
    module = _random_net(spec, seed=2)
    theta = flatten_params(module, spec).astype(float)
    f = casadi_residual(spec, kind)
    x, u, t, psi = _random_inputs(spec, rng, 50)
    with torch.no_grad():
        r_torch = module(torch.from_numpy(network_input(x, u, t, spec).astype(np.float32))).numpy()
    r_ca = np.stack([np.array(f(x[k], u[k], psi[k], theta)).ravel() for k in range(len(x))])
    assert np.abs(r_torch).max() > 1e-2  # a non-trivial network
    np.testing.assert_allclose(r_ca, r_torch, atol=1e-6, rtol=0)
    # The same weights in float64 torch agree to rounding: the layouts are identical.
    module64 = copy.deepcopy(module).double()
    with torch.no_grad():
        r64 = module64(torch.from_numpy(network_input(x, u, t, spec))).numpy()
    np.testing.assert_allclose(r_ca, r64, atol=1e-12, rtol=0)


def test_psi_is_ignored_without_time():
    spec = _spec('t2s_no_time')
    theta = flatten_params(_random_net(spec, 3), spec).astype(float)
    f = casadi_residual(spec)
    x, u = np.full(6, 0.1), np.full(2, 0.13)
    assert f.size1_in(2) == spec.embed_dim
    np.testing.assert_array_equal(np.array(f(x, u, time_embedding(0.3), theta)),
                                  np.array(f(x, u, time_embedding(5.1), theta)))


@pytest.mark.parametrize('kind', KINDS)
@pytest.mark.parametrize('method', LEARNING_METHODS)
def test_hand_jacobian_equals_casadi_ad_and_torch_finite_difference(method, kind):
    spec = _spec(method)
    rng = np.random.default_rng(4)
    module = _random_net(spec, seed=5)
    theta = flatten_params(module, spec).astype(float)
    fj = casadi_residual_jac(spec, kind)
    # CasADi AD of the forward function.
    f = casadi_residual(spec, 'SX')
    xs, us = ca.SX.sym('x', 6), ca.SX.sym('u', 2)
    ps, th = ca.SX.sym('p', spec.embed_dim), ca.SX.sym('th', spec.n_params)
    r = f(xs, us, ps, th)
    f_ad = ca.Function('ad', [xs, us, ps, th], [ca.jacobian(r, ca.vertcat(xs, us))])
    module64 = copy.deepcopy(module).double()

    def torch_r(z8: np.ndarray, tk: float) -> np.ndarray:
        inp = network_input(z8[:6], z8[6:], tk, spec)
        with torch.no_grad():
            return module64(torch.from_numpy(inp)).numpy()

    x, u, t, psi = _random_inputs(spec, rng, 10)
    h = 1e-6
    for k in range(len(x)):
        r_k, jac = (np.array(v) for v in fj(x[k], u[k], psi[k], theta))
        assert jac.shape == (3, 8)
        np.testing.assert_allclose(r_k.ravel(), np.array(f(x[k], u[k], psi[k], theta)).ravel(), atol=1e-14)
        np.testing.assert_allclose(jac, np.array(f_ad(x[k], u[k], psi[k], theta)), atol=1e-12, rtol=0)
        z = np.concatenate([x[k], u[k]])
        fd = np.stack([(torch_r(z + h * e, t[k]) - torch_r(z - h * e, t[k])) / (2 * h) for e in np.eye(8)], axis=1)
        np.testing.assert_allclose(jac, fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize('impl', ('map', 'batched'))
@pytest.mark.parametrize('kind', KINDS)
@pytest.mark.parametrize('method', ('neural', 't2s'))
def test_stage_map_equals_per_stage_calls(method, kind, impl):
    spec = _spec(method)
    n = 20
    rng = np.random.default_rng(6)
    theta = flatten_params(_random_net(spec, 7), spec).astype(float)
    x, u, t, psi = _random_inputs(spec, rng, n)
    fmap = casadi_residual_jac_map(spec, n, kind, impl)
    assert [fmap.size_in(j) for j in range(4)] == [(6, n), (2, n), (spec.embed_dim, n), (spec.n_params, 1)]
    big_r, big_j = (np.array(v) for v in fmap(x.T, u.T, psi.T, theta))
    assert big_r.shape == (3, n) and big_j.shape == (3, 8 * n)
    fj = casadi_residual_jac(spec, kind)
    for k in range(n):
        r_k, j_k = (np.array(v) for v in fj(x[k], u[k], psi[k], theta))
        np.testing.assert_allclose(big_r[:, k], r_k.ravel(), atol=1e-13, rtol=0)
        np.testing.assert_allclose(big_j[:, 8 * k:8 * k + 8], j_k, atol=1e-13, rtol=0)


def test_flatten_load_round_trip_and_naming():
    spec = _spec('t2s')
    module = make_torch_module(spec)
    assert [n for n, _ in module.named_parameters()] == [n for n, _ in spec.param_layout()]
    flat = np.random.default_rng(8).normal(size=spec.n_params).astype(np.float32)
    load_flat_params(module, spec, flat)
    out = flatten_params(module, spec)
    assert out.dtype == np.float32 and out.shape == (6979,)
    np.testing.assert_array_equal(out, flat)
    # Row-major tensor order, slow first, fast last.
    np.testing.assert_array_equal(module.layer1.weight.detach().numpy(), flat[:64 * 40].reshape(64, 40))
    np.testing.assert_array_equal(module.layer3.bias.detach().numpy(), flat[-3:])
    np.testing.assert_array_equal(flatten_params(module, spec, 'fast'), flat[spec.set_slices()['fast']])
    load_flat_params(module, spec, np.zeros(195, np.float32), set_name='fast')
    np.testing.assert_array_equal(flatten_params(module, spec, 'slow'), flat[spec.set_slices()['slow']])
    with pytest.raises(ValueError):
        load_flat_params(module, spec, flat[:-1])


@pytest.mark.parametrize('method', LEARNING_METHODS)
def test_zero_output_init_gives_exactly_zero(method):
    spec = _spec(method)
    module = make_torch_module(spec, zero_output=True, generator=torch.Generator().manual_seed(0))
    x, u, t, psi = _random_inputs(spec, np.random.default_rng(9), 16)
    with torch.no_grad():
        r = module(torch.from_numpy(network_input(x, u, t, spec).astype(np.float32))).numpy()
    assert np.all(r == 0.0)
    theta = flatten_params(module, spec).astype(float)
    assert np.any(theta[spec.set_slices()['slow']] != 0.0)
    r_ca, jac = casadi_residual_jac(spec)(x[0], u[0], psi[0], theta)
    assert np.all(np.array(r_ca) == 0.0) and np.all(np.array(jac) == 0.0)


def test_header_round_trip_and_rejects():
    label = encode_header('fast', 12, 119, 't2s', 'abcdef012345')
    assert label == 't2s_weights;set=fast;version=12;step=119;method=t2s;arch=abcdef012345'
    head = parse_header(label)
    assert (head.set_name, head.version, head.step, head.method, head.arch) == ('fast', 12, 119, 't2s', 'abcdef012345')
    assert parse_header(encode_header('slow', 0, -1, 'neural', 'ff')).step == -1
    for bad in ('', 'weights;set=fast', 't2s_weights;set=fast;version=1;step=0;method=t2s',
                't2s_weights;set=mid;version=1;step=0;method=t2s;arch=a',
                't2s_weights;set=fast;version=x;step=0;method=t2s;arch=a',
                't2s_weights;set=fast;version=1;step=0;method=t2s;arch=a;extra=1',
                't2s_weights;set=fast;version=-1;step=0;method=t2s;arch=a'):
        with pytest.raises(ValueError):
            parse_header(bad)
    with pytest.raises(ValueError):
        encode_header('fast', 1, 0, 'bad;name', 'a')
    assert parse_tensor_label('layer3.weight:3x64') == ('layer3.weight', (3, 64))
    assert parse_tensor_label('layer3.bias:3') == ('layer3.bias', (3,))


def _weight_set(spec: NetworkSpec, set_name: str = 'fast') -> WeightSet:
    flat = flatten_params(_random_net(spec, 10), spec)
    return WeightSet.from_params(spec, set_name, flat, version=3, step=29, method='t2s')


def test_weight_set_layout_round_trip():
    spec = _spec('t2s')
    for set_name in ('fast', 'slow'):
        ws = _weight_set(spec, set_name)
        validate_weight_set(ws, spec, expected_method='t2s')
        dims = ws.layout_dims()
        assert dims[0] == (ws.header, ws.data.size, ws.data.size)
        back = WeightSet.from_layout(dims, ws.data)
        assert (back.set_name, back.version, back.step, back.method, back.arch, back.tensors) == \
               (ws.set_name, ws.version, ws.step, ws.method, ws.arch, ws.tensors)
        np.testing.assert_array_equal(back.data, ws.data)
    assert _weight_set(spec).layout_dims()[1:] == [('layer3.weight:3x64', 192, 0), ('layer3.bias:3', 3, 192)]
    theta = np.zeros(spec.n_params)
    insert_weight_set(theta, _weight_set(spec, 'fast'), spec)
    assert np.all(theta[:6784] == 0) and np.any(theta[6784:] != 0)
    with pytest.raises(ValueError):  # a tensor offset that does not match
        WeightSet.from_layout([dims[0], ('layer1.weight:64x40', 2560, 1)] + dims[2:], ws.data)


def _variant(good: WeightSet, **kw) -> WeightSet:
    fields = dict(set_name=good.set_name, version=good.version, step=good.step, method=good.method,
                  arch=good.arch, tensors=good.tensors, data=good.data)
    fields.update(kw)
    return WeightSet(**fields)


_BAD_SETS = {
    'wrong size': lambda g: _variant(g, data=g.data[:-1]),
    'nan': lambda g: _variant(g, data=np.where(np.arange(g.data.size) == 5, np.nan, g.data)),
    'inf': lambda g: _variant(g, data=np.where(np.arange(g.data.size) == 0, np.inf, g.data)),
    'wrong names': lambda g: _variant(g, tensors=(('layer2.weight', (3, 64)), ('layer3.bias', (3,)))),
    'wrong shapes': lambda g: _variant(g, tensors=(('layer3.weight', (64, 3)), ('layer3.bias', (3,)))),
    'wrong arch': lambda g: _variant(g, arch=NetworkSpec((64, 64), use_time=False, **PLANAR_SIZES).arch_hash()),
    'fast data labelled slow': lambda g: _variant(g, set_name='slow'),
}
_BAD_REASONS = {'wrong size': 'floats', 'nan': 'non-finite', 'inf': 'non-finite', 'wrong names': 'tensors',
                'wrong shapes': 'tensors', 'wrong arch': 'arch', 'fast data labelled slow': 'tensors'}


@pytest.mark.parametrize('case', sorted(_BAD_SETS))
def test_validate_weight_set_rejects_bad_sets(case):
    spec = _spec('t2s')
    good = _weight_set(spec)
    validate_weight_set(good, spec)
    with pytest.raises(ValueError, match=_BAD_REASONS[case]):
        validate_weight_set(_BAD_SETS[case](good), spec)


def test_validate_weight_set_checks_method_and_network():
    spec = _spec('t2s')
    good = _weight_set(spec)
    validate_weight_set(good, spec, expected_method='t2s')
    with pytest.raises(ValueError, match='method'):
        validate_weight_set(good, spec, expected_method='neural')
    with pytest.raises(ValueError, match='arch'):
        validate_weight_set(good, NetworkSpec((64, 64), use_time=False, **PLANAR_SIZES))

