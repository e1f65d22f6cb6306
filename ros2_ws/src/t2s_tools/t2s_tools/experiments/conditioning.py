"""Conditioning probe of the RTI MPC along a reference-loop episode (ROS-free).

Every ``every`` control steps (and at every failed solve) :func:`probe_episode` records, for the
Gauss-Newton step the controller just took: the condensed QP Hessian's largest |entry|, extreme
eigenvalues and condition number; the one-interval dynamics ``A_k = dF/dx`` of every stage at the
step's linearisation point, nominal (residual and its Jacobian zero) and with the residual chained
in (``A_k = F_x + F_r dr/dx``): the largest spectral radius over the stages and the spectral norm of
the horizon's transition ``A_{N-1} ... A_0``; the spectral norms of the residual's Jacobians
``dr/dx`` and ``dr/du`` and the column norms of ``dr/d[x, u]`` (which state or input the residual
is steepest in); the residual's magnitude; the fallback state and the tracking error.

It reads what the MPC computed (the QP data block, the inputs of its QP-data function, captured
at each call) and evaluates the MPC's own stage and residual functions
(:func:`t2s_controller.mpc_functions.stages_function`, the residual the MPC was built with), so it
models nothing twice and changes no number of the flight.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from t2s_controller.estimator import estimator_config_for
from t2s_controller.mpc import Mpc
from t2s_controller.mpc_functions import stages_function
from t2s_tools.bag.metrics import thrust_rate_rms
from t2s_tools.experiments.reference_loop import start_episode, transmitted


# ------------------------------------------------------------------------------------------------
# Pure functions
# ------------------------------------------------------------------------------------------------
def spectral_radius(a: np.ndarray) -> float:
    """Largest |eigenvalue| of the square matrix ``a`` (NaN if it has a non-finite entry)."""
    a = np.asarray(a, dtype=float)
    if not np.all(np.isfinite(a)):
        return float('nan')
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def spectral_norm(m: np.ndarray) -> float:
    """Largest singular value of ``m`` (0 for an empty matrix, NaN for a non-finite one)."""
    m = np.asarray(m, dtype=float)
    if not np.all(np.isfinite(m)):
        return float('nan')
    return float(np.linalg.norm(m, 2)) if m.size else 0.0


def dominant_mode(a: np.ndarray, names: Sequence[str], k: int = 3) -> tuple[complex, dict[str, float]]:
    """The eigenvalue of largest modulus of ``a`` (n, n) and the ``k`` largest |components| of its
    unit eigenvector, keyed by the state ``names`` (n); (NaN, {}) for a non-finite ``a``.
    """
    a = np.asarray(a, dtype=float)
    if not np.all(np.isfinite(a)):
        return complex('nan'), {}
    w, v = np.linalg.eig(a)
    i = int(np.argmax(np.abs(w)))
    comp = np.abs(v[:, i]) / np.linalg.norm(v[:, i])
    top = np.argsort(-comp)[:k]
    return complex(w[i]), {names[j]: float(comp[j]) for j in top}


def largest_entries(m: np.ndarray, rows: Sequence[str], cols: Sequence[str],
                    k: int = 4) -> list[tuple[str, str, float]]:
    """The ``k`` entries of ``m`` (r, c) of largest |value|, as (row name, column name, value)."""
    m = np.asarray(m, dtype=float)
    flat = np.argsort(-np.abs(np.nan_to_num(m, nan=np.inf)), axis=None)[:k]
    return [(rows[i], cols[j], float(m[i, j])) for i, j in zip(*np.unravel_index(flat, m.shape))]


def transition_norm(a_stages: Sequence[np.ndarray]) -> float:
    """Spectral norm of the product ``A_{n-1} ... A_1 A_0`` of the stages' one-interval matrices:
    how much the linearised horizon amplifies an initial deviation.
    """
    phi = np.eye(np.asarray(a_stages[0]).shape[0])
    if not all(np.all(np.isfinite(a)) for a in a_stages):
        return float('nan')
    for a in a_stages:
        phi = np.asarray(a, dtype=float) @ phi
    return spectral_norm(phi)


@dataclass(frozen=True)
class HessianStats:
    """Statistics of a symmetric QP Hessian."""

    max_abs: float
    """Largest |entry|."""
    eig_min: float
    """Smallest eigenvalue."""
    eig_max: float
    """Largest eigenvalue."""
    cond: float
    """``eig_max / eig_min`` (inf unless positive definite)."""


def hessian_stats(h: np.ndarray) -> HessianStats:
    """:class:`HessianStats` of the symmetric part of the square matrix ``h``; all NaN if ``h``
    has a non-finite entry.
    """
    h = np.asarray(h, dtype=float)
    if not np.all(np.isfinite(h)):
        nan = float('nan')
        return HessianStats(nan, nan, nan, nan)
    eig = np.linalg.eigvalsh(0.5 * (h + h.T))
    cond = float(eig[-1] / eig[0]) if eig[0] > 0.0 else float('inf')
    return HessianStats(float(np.max(np.abs(h))), float(eig[0]), float(eig[-1]), cond)


def column_norms(m: np.ndarray, names: Sequence[str]) -> dict[str, float]:
    """2-norm of each column of ``m`` (r, c), keyed by the ``c`` ``names``."""
    norms = np.linalg.norm(np.asarray(m, dtype=float), axis=0)
    return {name: float(v) for name, v in zip(names, norms, strict=True)}


# ------------------------------------------------------------------------------------------------
# The MPC's linearisation, read back
# ------------------------------------------------------------------------------------------------
class LinearisationProbe:
    """Copies the inputs of each call of the MPC's QP-data function (the linearisation point) and
    evaluates, on the latest, the MPC's stage functions with and without the residual.

    Args:
        mpc: the controller's MPC; its QP-data call is wrapped (the same call, its inputs copied
            first).
    """

    def __init__(self, mpc: Mpc) -> None:
        self.mpc = mpc
        bound = mpc._f_qp_data                          # noqa: SLF001 - the probe's subject
        self._args = bound._keep[0]                     # noqa: SLF001 - the arrays it reads
        self._h = mpc._qp_views['h']                    # noqa: SLF001
        self._residual = mpc._residual                  # noqa: SLF001
        self.point: dict[str, np.ndarray] = {}
        """Inputs of the latest QP-data call (x0, xbar, ubar, p, xref [, psi, theta])."""
        inner = bound.trigger

        def trigger() -> None:
            self.point = {name: arr.copy() for name, arr in self._args.items()}
            inner()

        bound.trigger = trigger
        n = mpc.config.horizon_steps
        model = mpc.model
        self._n, self._nx, self._nu, self._nr = n, model.nx, model.nu, model.n_residual
        self._stages = stages_function(mpc.config, model)

    @property
    def hessian(self) -> np.ndarray:
        """Condensed Hessian of the latest Gauss-Newton step, (nu N, nu N)."""
        nv = self._nu * self._n
        return self._h.reshape(nv, nv).copy()

    def stage_matrices(self) -> dict[str, np.ndarray]:
        """At the latest linearisation point: ``a_nom`` and ``a`` (N, nx, nx), ``b_nom`` and ``b``
        (N, nx, nu), the stages' A and B without and with the residual; ``r`` (N, nr) the
        residual, ``jx`` (N, nr, nx) and ``ju`` (N, nr, nu) its Jacobians (zero without one).
        """
        n, nx, nu, nr = self._n, self._nx, self._nu, self._nr
        pt = self.point
        xs, us, p = pt['xbar'][:n].T, pt['ubar'].T, pt['p'].T
        if self._residual is not None and 'theta' in pt:
            r_mat, jac = self._residual(xs, us, pt['psi'].T, pt['theta'])
            r_mat, jac = np.array(r_mat), np.array(jac)
        else:
            r_mat, jac = np.zeros((nr, n)), np.zeros((nr, (nx + nu) * n))
        _, a_full, b_full = self._stages(xs, us, p, r_mat, jac)
        _, a_nom, b_nom = self._stages(xs, us, p, np.zeros((nr, n)), np.zeros((nr, (nx + nu) * n)))
        split = lambda m, w: np.array(m).reshape(m.shape[0], n, w).transpose(1, 0, 2)  # noqa: E731
        j = split(jac, nx + nu)
        return {'a': split(np.array(a_full), nx), 'a_nom': split(np.array(a_nom), nx),
                'b': split(np.array(b_full), nu), 'b_nom': split(np.array(b_nom), nu),
                'r': r_mat.T, 'jx': j[:, :, :nx], 'ju': j[:, :, nx:]}


# ------------------------------------------------------------------------------------------------
# One episode
# ------------------------------------------------------------------------------------------------
@dataclass
class ProbeSample:
    """The figures of one probed control step (``*_max``: the largest over the N stages)."""

    step: int
    t_s: float
    status: int
    """The MPC step's status (0 ok)."""
    fallback: bool
    """Flying on the nominal model (residual off) at this step."""
    error_m: float
    """True position error at this step, m."""
    h_max_abs: float
    h_eig_min: float
    h_eig_max: float
    h_cond: float
    rho_a_nom_max: float
    """Largest spectral radius of A_k over the stages, nominal model."""
    rho_a_max: float
    """The same with the residual chained in."""
    phi_nom: float
    """Spectral norm of A_{N-1}...A_0, nominal."""
    phi: float
    """The same with the residual."""
    b_nom_norm_max: float
    """Largest ||B_k||_2 = ||dF/du|| over the stages, nominal."""
    b_norm_max: float
    """The same with the residual."""
    jx_norm_max: float
    """Largest ||dr/dx||_2 over the stages."""
    ju_norm_max: float
    """Largest ||dr/du||_2 over the stages."""
    r_norm_max: float
    """Largest |r| over the stages."""
    jac_columns: dict[str, float] = field(default_factory=dict)
    """Stage 0: 2-norm of each column of dr/d[x, u] (by state and input name)."""
    ju_rows: dict[str, float] = field(default_factory=dict)
    """Stage 0: 2-norm of each row of dr/du (by the name of the state whose derivative the
    residual output corrects)."""
    jx_rows: dict[str, float] = field(default_factory=dict)
    """Stage 0: the same of dr/dx."""
    worst_stage: int = 0
    """Stage whose A (with the residual) has the largest spectral radius."""
    eig_re: float = 0.0
    """Real part of that A's eigenvalue of largest modulus."""
    eig_im: float = 0.0
    """Its imaginary part."""
    eig_mode: dict[str, float] = field(default_factory=dict)
    """The largest |components| of its unit eigenvector, by state name."""
    jx_top: list[tuple[str, str, float]] = field(default_factory=list)
    """That stage's largest entries of dr/dx: (residual output, state, value)."""
    ju_top: list[tuple[str, str, float]] = field(default_factory=list)
    """That stage's largest entries of dr/du: (residual output, input, value)."""


def probe_sample(probe: LinearisationProbe, step: int, t_s: float, status: int, fallback: bool,
                 error_m: float, names: Sequence[str], out_names: Sequence[str]) -> ProbeSample:
    """The :class:`ProbeSample` of the MPC's latest Gauss-Newton step (``names``: of the states
    and inputs, ``out_names``: of the residual's outputs).
    """
    hs = hessian_stats(probe.hessian)
    m = probe.stage_matrices()
    n = len(m['a'])
    nx = m['a'].shape[1]

    def largest(fn, key: str) -> float:
        return float(np.max([fn(m[key][k]) for k in range(n)]))   # NaN propagates

    rho = np.array([spectral_radius(m['a'][k]) for k in range(n)])
    worst = int(np.argmax(np.nan_to_num(rho, nan=np.inf)))
    eig, mode = dominant_mode(m['a'][worst], names[:nx])
    return ProbeSample(
        step=step, t_s=t_s, status=int(status), fallback=fallback, error_m=error_m,
        h_max_abs=hs.max_abs, h_eig_min=hs.eig_min, h_eig_max=hs.eig_max, h_cond=hs.cond,
        rho_a_nom_max=largest(spectral_radius, 'a_nom'), rho_a_max=float(np.max(rho)),
        phi_nom=transition_norm(m['a_nom']), phi=transition_norm(m['a']),
        b_nom_norm_max=largest(spectral_norm, 'b_nom'), b_norm_max=largest(spectral_norm, 'b'),
        jx_norm_max=largest(spectral_norm, 'jx'), ju_norm_max=largest(spectral_norm, 'ju'),
        r_norm_max=float(np.max(np.linalg.norm(m['r'], axis=1))),
        jac_columns=column_norms(np.hstack([m['jx'][0], m['ju'][0]]), names),
        ju_rows=column_norms(m['ju'][0].T, out_names), jx_rows=column_norms(m['jx'][0].T, out_names),
        worst_stage=worst, eig_re=eig.real, eig_im=eig.imag, eig_mode=mode,
        jx_top=largest_entries(m['jx'][worst], out_names, names[:nx]),
        ju_top=largest_entries(m['ju'][worst], out_names, names[nx:]))


def probe_episode(method: Any, task: str, disturbance: Any, seed: int, duration_s: float,
                  plant: Any, every: int = 10, estimator: bool = True,
                  learner: dict[str, Any] | None = None,
                  learner_state_source: str | None = None) -> dict[str, Any]:
    """Fly one reference-loop episode (:func:`start_episode`), probing every ``every`` steps and at
    every failed solve.

    Args:
        method: a loaded :class:`~t2s_common.core.methods.MethodConfig` (sized for ``plant``).
        task, disturbance, seed, duration_s, plant: the episode.
        every: control steps between two probes.
        estimator: fly on the estimator's estimate (the plant's defaults), as the controller's
            ``state_source: estimate``; False: on the measurement.
        learner: :class:`~t2s_learner.learner.LearnerConfig` fields over the defaults.
        learner_state_source: the states the learner pairs ('sensor' or 'estimate'; None: the
            plant's default, as :func:`start_episode`).

    Returns:
        ``{'samples': [ProbeSample as dict], 'summary': {...}}``; the summary has the episode's
        mean error, counters (fallback_steps, gate_refusals, failed_solves, fallbacks), the
        commands' thrust_rate_rms, its end reason and its number of steps.
    """
    est = estimator_config_for(plant, 1.0 / 50.0) if estimator else None
    states = [i.name for i in plant.state_idx]
    names = states + [i.name for i in plant.input_idx]
    out_names = [states[i] for i in plant.residual_idx]
    samples: list[ProbeSample] = []
    errors: list[float] = []
    commands: list[np.ndarray] = []
    reason = 'duration_reached'
    with start_episode(method, task, disturbance, seed, duration_s, plant=plant,
                       estimator=est, learner_state_source=learner_state_source,
                       learner=learner) as ep:
        ctrl = ep.controller
        probe = LinearisationProbe(ctrl.mpc)
        x_true = transmitted(ep.plant, ep.sim.state())
        for s in ep.steps():
            ref = ctrl.reference.state(s.t_s)
            error = float(ep.plant.tracking_error(x_true[None], ref[None])[0])
            errors.append(error)
            if s.k % every == 0 or s.result.status != 0:
                samples.append(probe_sample(probe, s.k, s.t_s, s.result.status,
                                            bool(ctrl.fallback), error, names, out_names))
            commands.append(s.outcome.applied_u)
            x_true = s.state
            if s.crash is not None:
                reason = s.crash
    summary = {'mean_error_m': float(np.mean(errors)), 'steps': len(errors), 'reason': reason,
               'fallbacks': ctrl.fallbacks, 'fallback_steps': ctrl.fallback_steps,
               'gate_refusals': ctrl.gate_refusals, 'failed_solves': ctrl.failed_solves,
               'thrust_rate_rms': thrust_rate_rms(np.array(commands), ep.plant.u_hover)}
    return {'samples': [asdict(s) for s in samples], 'summary': summary}


def first_step(samples: Sequence[dict], key: str, threshold: float) -> int | None:
    """Control step of the first sample whose ``key`` exceeds ``threshold`` (None: never)."""
    for s in samples:
        if s[key] > threshold:
            return int(s['step'])
    return None

