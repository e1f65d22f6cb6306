"""Task references and the tracking error metric."""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2s_common.plants.planar_model import StateIdx
from t2s_common.plants.planar_reference import TASKS, Reference, mean_error, tracking_error

DURATION_S = 20.0
OMEGA = 2.0 * math.pi / DURATION_S


def test_tasks() -> None:
    assert TASKS == ('stabilization', 'circle', 'figure8')


def test_stabilization_is_constant() -> None:
    ref = Reference('stabilization')
    for t in (0.0, 3.3, 20.0):
        assert np.array_equal(ref.state(t), [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize('t_s', [0.0, 1.7, 5.0, 12.34, 20.0])
def test_circle_values(t_s: float) -> None:
    s = Reference('circle', DURATION_S).state(t_s)
    w = OMEGA
    np.testing.assert_allclose(
        s, [0.5 * math.cos(w * t_s), -0.5 * w * math.sin(w * t_s),
            1.0 + 0.5 * math.sin(w * t_s), 0.5 * w * math.cos(w * t_s), 0.0, 0.0],
        rtol=0.0, atol=1e-14)


@pytest.mark.parametrize('t_s', [0.0, 1.7, 5.0, 12.34, 20.0])
def test_figure8_values(t_s: float) -> None:
    s = Reference('figure8', DURATION_S).state(t_s)
    w = OMEGA
    assert s[StateIdx.X] == pytest.approx(0.5 * math.sin(w * t_s), abs=1e-14)
    assert s[StateIdx.Z] == pytest.approx(1.0 + 0.5 * math.sin(w * t_s) * math.cos(w * t_s),
                                          abs=1e-14)
    assert s[StateIdx.PHI] == 0.0 and s[StateIdx.VPHI] == 0.0


def test_landmarks() -> None:
    circle = Reference('circle', DURATION_S)
    np.testing.assert_allclose(circle.position(0.0), [0.5, 1.0], atol=1e-15)
    np.testing.assert_allclose(circle.position(5.0), [0.0, 1.5], atol=1e-15)
    np.testing.assert_allclose(circle.position(20.0), [0.5, 1.0], atol=1e-15)
    fig8 = Reference('figure8', DURATION_S)
    np.testing.assert_allclose(fig8.position(2.5), [0.5 * math.sqrt(0.5), 1.25], atol=1e-15)
    np.testing.assert_allclose(fig8.position(10.0), [0.0, 1.0], atol=1e-15)


@pytest.mark.parametrize('task', TASKS)
@pytest.mark.parametrize('duration_s', [20.0, 7.0])
def test_velocities_match_finite_differences(task: str, duration_s: float) -> None:
    ref = Reference(task, duration_s)
    h = 1e-5
    for t in np.linspace(0.0, duration_s, 13):
        fd = (ref.state(t + h) - ref.state(t - h)) / (2.0 * h)
        s = ref.state(t)
        assert s[StateIdx.VX] == pytest.approx(fd[StateIdx.X], abs=1e-8)
        assert s[StateIdx.VZ] == pytest.approx(fd[StateIdx.Z], abs=1e-8)


@pytest.mark.parametrize('task', TASKS)
def test_horizon_rows(task: str) -> None:
    ref = Reference(task)
    hor = ref.horizon(3.1, 0.05, 21)
    assert hor.shape == (21, 6)
    for k in (0, 7, 20):
        np.testing.assert_allclose(hor[k], ref.state(3.1 + k * 0.05), rtol=0.0, atol=1e-15)
    assert ref.horizon(0.0, 0.05, 0).shape == (0, 6)


def test_position_shape() -> None:
    pos = Reference('circle').position(1.0)
    assert pos.shape == (2,)


def test_invalid_task_and_duration() -> None:
    with pytest.raises(ValueError, match='task'):
        Reference('square')
    with pytest.raises(ValueError, match='duration_s'):
        Reference('circle', 0.0)


def test_tracking_error_position_and_full_refs() -> None:
    states = np.zeros((3, 6))
    states[:, StateIdx.X] = [3.0, 0.0, 1.0]
    states[:, StateIdx.Z] = [4.0, 1.0, 1.0]
    states[:, StateIdx.VX] = 100.0  # velocities never count
    pos_refs = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(tracking_error(states, pos_refs), [5.0, 0.0, 1.0])
    full_refs = np.zeros((3, 6))
    full_refs[:, StateIdx.Z] = [0.0, 1.0, 1.0]
    full_refs[:, StateIdx.PHI] = 9.0
    np.testing.assert_allclose(tracking_error(states, full_refs), [5.0, 0.0, 1.0])
    assert mean_error(states, pos_refs) == pytest.approx(2.0)


def test_tracking_error_against_a_reference_horizon() -> None:
    ref = Reference('figure8')
    refs = ref.horizon(0.0, 0.02, 1000)
    assert np.all(tracking_error(refs, refs) == 0.0)
    shifted = refs.copy()
    shifted[:, StateIdx.Z] += 0.01
    assert mean_error(shifted, refs) == pytest.approx(0.01, rel=1e-9)


def test_tracking_error_shape_errors() -> None:
    with pytest.raises(ValueError, match='length'):
        tracking_error(np.zeros((3, 6)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match='refs'):
        tracking_error(np.zeros((3, 6)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match='states'):
        tracking_error(np.zeros((3, 4)), np.zeros((3, 2)))
