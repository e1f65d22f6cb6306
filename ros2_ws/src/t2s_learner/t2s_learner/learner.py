"""Learner core (ROS-free): training samples and the scheduled residual updates of one method.

One verb: after inserting sample i with :meth:`Learner.add_transition`, :meth:`Learner.update` runs
the schedules due after sample i (Algorithm 1, see :mod:`t2s_common.core.methods`) and returns the
new weight sets to publish. The samples are kept in :mod:`t2s_learner.buffers`. The learner node and
the ROS-free reference loop call the same code.

Everything vehicle-specific comes from the plant (:class:`t2s_common.plants.Plant`; planar by
default): the state and input sizes, the residual's state indices, the nominal model of the targets
(:meth:`~t2s_common.plants.Plant.nominal_acceleration`, :meth:`~t2s_common.plants.Plant.nominal_step`)
and the centre and scale of the input normalisation. Where a plant is expected, anything
:func:`~t2s_common.plants.as_plant` takes is accepted (:data:`~t2s_common.plants.PlantLike`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from t2s_common.core.methods import TARGET_MODES, MethodConfig, UpdateSchedule
from t2s_common.core.network import SET_NAMES, NetworkSpec, network_input, time_embedding
from t2s_common.core.network import input_normalisation as _input_normalisation
from t2s_common.core.network_torch import flatten_params, input_jacobian, make_torch_module
from t2s_common.core.weights import WeightSet
from t2s_common.plants import PlantLike, as_plant
from t2s_learner.buffers import Reservoir, SampleBuffer
from t2s_learner.learner_state import LearnerState
from t2s_learner.optim import loss as _loss
from t2s_learner.optim import make_optimizer, output_layer_grads


def sample_target(x_i: np.ndarray, u_i: np.ndarray, x_next: np.ndarray, dt_s: float,
                  plant: PlantLike, mode: str = 'finite_difference') -> np.ndarray:
    """Residual target (len(residual_idx),) of the derivatives of the states at the plant's
    ``residual_idx`` (planar: [vx, vz, vphi], m/s^2, m/s^2, rad/s^2; 3D: [v (3), w (3)]).

    ``mode='finite_difference'`` (the paper's definition, literally): (v_{i+1} - v_i) / dt_s minus the nominal
    acceleration :meth:`~t2s_common.plants.Plant.nominal_acceleration` at (x_i, u_i) (nominal
    parameters, no disturbance), v = the states at ``residual_idx``.

    ``mode='rk4'``: (v_{i+1} - Phi(x_i, u_i)_v) / dt_s, Phi = one RK4 step of the nominal dynamics
    over dt_s with the held input (:meth:`~t2s_common.plants.Plant.nominal_step`) - the constant
    acceleration that, added to the nominal model over
    the interval, reproduces the observed velocity. The finite difference also contains the change
    of the nominal acceleration over the interval (e.g. (T/m) cos(phi) vphi dt/2, ~0.1 m/s^2 in the
    initial transient), which the MPC's own RK4 model already integrates; the network would learn
    that artefact as a spurious state-dependent residual (docs/learning_investigation.md). Both
    coincide when the nominal acceleration is constant over the interval.
    """
    plant = as_plant(plant)
    vel = list(plant.residual_idx)
    x_i = np.asarray(x_i, dtype=float)
    u_i = np.asarray(u_i, dtype=float)
    x_next = np.asarray(x_next, dtype=float)
    if mode == 'finite_difference':
        return (x_next[vel] - x_i[vel]) / dt_s - plant.nominal_acceleration(x_i, u_i)
    if mode == 'rk4':
        return (x_next[vel] - plant.nominal_step(x_i[None], u_i[None], dt_s)[0, vel]) / dt_s
    raise ValueError(f'target mode must be one of {TARGET_MODES}, got {mode!r}')


def input_normalisation(plant: PlantLike,
                        input_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed affine input map of :attr:`LearnerConfig.normalize_inputs`: ``(offset, scale)``, each
    (input_dim,), normalised input = (input - offset) / scale
    (:func:`t2s_common.core.network.input_normalisation`; the feature models apply it themselves).
    """
    return _input_normalisation(as_plant(plant), input_dim)


def make_sample(x_i: np.ndarray, u_i: np.ndarray, x_next: np.ndarray, t_i: float, dt_s: float,
                plant: PlantLike, embed_dim: int = 32,
                mode: str = 'finite_difference') -> tuple[np.ndarray, np.ndarray]:
    """Training sample of the transition (x_i, u_i) -> x_next observed at time ``t_i`` (s).

    Returns:
        ``(features, target)``: features ``[x_i (nx), u_i (nu), psi(t_i) (embed_dim)]`` and the
        target of :func:`sample_target` (len(residual_idx),). A network without time uses only
        the first nx + nu features (the buffer stores t_i, the embedding is rebuilt per network).
    """
    features = np.concatenate([np.asarray(x_i, dtype=float), np.asarray(u_i, dtype=float),
                               time_embedding(t_i, embed_dim)])
    return features, sample_target(x_i, u_i, x_next, dt_s, plant, mode)


# ----------------------------------------------------------------------------------------------
# Learner
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LearnerConfig:
    """Settings of the online learner."""

    method: MethodConfig
    """Method (network and update schedules); must have a network."""
    dt_s: float = 0.02
    """Control period (s): the time between x_i and x_{i+1}."""
    buffer_capacity: int = 5000
    """Number of latest samples kept."""
    seed: int = 0
    """Seed of the network initialisation and of the uniform batch draws."""
    torch_threads: int = 1
    """``torch.set_num_threads`` of the process."""
    target: str | None = None
    """Residual target of :func:`sample_target`; None: the method's
    (:attr:`~t2s_common.core.methods.MethodConfig.target`, 'rk4' unless it says otherwise: a
    deliberate deviation from the paper's literal finite difference, 'finite_difference', see
    docs/learning_investigation.md)."""
    normalize_inputs: bool = True
    """Train on inputs mapped by :func:`input_normalisation` (default). The published weights are
    folded back into layer 1 (W1 / scale, b1 - W1 (offset / scale)), so they act on raw inputs
    exactly like the controller's network expects: the weight layout, arch hash and the controller
    are unchanged. False: train on raw inputs. A feature model normalises its own inputs (its
    spec's ``input_offset`` and ``input_scale``) and ignores this."""
    jacobian_penalty: float | None = None
    """Weight of a penalty on the residual's steepness in the state, ``mean over the batch of
    ||dr/dx||_F^2`` (raw state units, the Jacobian the MPC chains into its linearisation), added
    to the loss of every update; None: the method's
    (:attr:`~t2s_common.core.methods.MethodConfig.jacobian_penalty`). On closed-loop data the
    commands follow the state, so the fit leaves dr/dx free along directions the flight never
    excites; a steep one makes the MPC's linearised dynamics unstable (docs/performance.md,
    conditioning)."""
    input_jacobian_penalty: float | None = None
    """Weight of the same penalty on the residual's steepness in the input, ``||dr/du||_F^2``
    (raw input units); None: the method's. The fit leaves dr/du as free as dr/dx, and a steep
    dr/du changes the MPC's control authority."""

    def __post_init__(self) -> None:
        if self.method.network is None:
            raise ValueError(f'method {self.method.name!r} has no residual network: nothing to learn')
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f'LearnerConfig.dt_s must be > 0, got {self.dt_s!r}')
        if int(self.torch_threads) != self.torch_threads or self.torch_threads < 1:
            raise ValueError(f'LearnerConfig.torch_threads must be an integer >= 1, got {self.torch_threads!r}')
        if self.target is None:
            object.__setattr__(self, 'target', self.method.target)
        if self.target not in TARGET_MODES:
            raise ValueError(f'LearnerConfig.target must be one of {TARGET_MODES}, got {self.target!r}')
        for schedule in self.method.schedules:
            if schedule.batch_mode == 'fifo_reservoir' and schedule.fifo_size >= self.buffer_capacity:
                raise ValueError(f'schedule {schedule.key!r}: fifo_size {schedule.fifo_size} must be '
                                 f'smaller than the buffer capacity {self.buffer_capacity}')
        object.__setattr__(self, 'normalize_inputs', bool(self.normalize_inputs))
        for key in ('jacobian_penalty', 'input_jacobian_penalty'):
            value = getattr(self, key)
            value = getattr(self.method, key) if value is None else value
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'LearnerConfig.{key} must be >= 0, got {value!r}')
            object.__setattr__(self, key, float(value))


@dataclass(frozen=True)
class WeightUpdate:
    """Result of one scheduled update."""

    schedule: UpdateSchedule
    """The schedule that ran."""
    sample_index: int
    """Index i of the newest sample trained on (samples 0..i were available)."""
    weight_sets: tuple[WeightSet, ...]
    """New weight set of each parameter set the update touched (step = sample_index)."""
    loss_before: float
    """Batch loss before the first optimizer step (mean over samples of the squared error norm)."""
    loss_after: float
    """Batch loss after the last optimizer step."""
    compute_ms: float
    """Wall time of the update (batch, training, weight extraction), ms."""
    batch_size: int
    """Number of samples in the batch."""
    variance: tuple[float, ...] | None = None
    """Posterior variance of the residual (one per output) at the newest sample's input, for a
    trainer that has one (stgp), else None."""


class Learner(LearnerState):
    """Data buffer, residual network and the scheduled updates of one method.

    Each schedule has its own optimizer (:func:`~t2s_learner.optim.make_optimizer`: Adam or plain
    gradient steps) over exactly the parameters of its sets (fast = output layer, slow = hidden
    layers), created once so its moment estimates persist across updates.
    A ``fifo_reservoir`` schedule has its own :class:`Reservoir` (seeded from the learner's seed).

    Args:
        config: the learner's settings; its method's network must have the plant's sizes (load
            it with :func:`~t2s_common.core.methods.load_method`'s ``plant``).
        plant: the vehicle (:func:`~t2s_common.plants.as_plant`; default: the default plant).
    """

    def __init__(self, config: LearnerConfig, plant: PlantLike = None) -> None:
        self._config = config
        self._plant = as_plant(plant)
        self._method = config.method
        self._spec: NetworkSpec = config.method.network
        n_target = len(self._plant.residual_idx)
        if (self._spec.nx, self._spec.nu, self._spec.n_out) != (self._plant.nx, self._plant.nu, n_target):
            raise ValueError(
                f'the network of method {self._method.name!r} has nx={self._spec.nx}, '
                f'nu={self._spec.nu}, n_out={self._spec.n_out} but plant {self._plant.name!r} needs '
                f'{self._plant.nx}, {self._plant.nu}, {n_target}: load the method with '
                f'load_method(name, plant={self._plant.name!r})')
        torch.set_num_threads(int(config.torch_threads))
        torch.use_deterministic_algorithms(True)
        torch.manual_seed(config.seed)
        self._torch_gen = torch.Generator().manual_seed(config.seed)
        self._rng = np.random.default_rng(config.seed)
        self._buffer = SampleBuffer(config.buffer_capacity, nx=self._plant.nx, nu=self._plant.nu,
                                    n_target=n_target)
        #: Per schedule: its reservoir of older samples ('fifo_reservoir' batches), else None.
        self._reservoirs: list[Reservoir | None] = [
            Reservoir(s.reservoir_size, np.random.default_rng([config.seed, k]), nx=self._plant.nx,
                      nu=self._plant.nu, n_target=n_target) if s.batch_mode == 'fifo_reservoir' else None
            for k, s in enumerate(self._method.schedules)]
        self._module = make_torch_module(self._spec, zero_output=self._method.zero_output_init,
                                         generator=self._torch_gen)
        named = dict(self._module.named_parameters())
        self._schedule_names: list[set[str]] = []
        self._optimizers = []
        for schedule in self._method.schedules:
            names = [n for s in schedule.sets for n in self._spec.set_names(s)]
            self._schedule_names.append(set(names))
            self._optimizers.append(make_optimizer(schedule, [named[n] for n in names]))
        #: Per schedule: it trains exactly the output layer (weight and bias, if any), so its
        #: gradient has a closed form (:func:`~t2s_learner.optim.output_layer_grads`).
        output_layer = [named[n] for n in self._spec.fast_names()]
        self._closed_form = [len(opt.params) == len(output_layer)
                             and all(a is b for a, b in zip(opt.params, output_layer))
                             for opt in self._optimizers]
        self._versions = {s: 0 for s in SET_NAMES}
        if config.normalize_inputs and not self._spec.is_feature_model:
            self._in_offset, self._in_scale = input_normalisation(self._plant, self._spec.input_dim)
        else:
            self._in_offset = self._in_scale = None
        #: The columns of the network input the Jacobian penalty takes (the state's, the input's
        #: or both) and what the module's Jacobian is divided by to give the penalised one: the
        #: input normalisation's scale over the square root of the column's weight.
        nx, nu = self._plant.nx, self._plant.nu
        weight = np.concatenate([np.full(nx, config.jacobian_penalty),
                                 np.full(nu, config.input_jacobian_penalty)])
        used = np.flatnonzero(weight)
        self._penalised = used.size > 0
        self._jac_cols = slice(int(used[0]), int(used[-1]) + 1) if self._penalised else slice(0, 0)
        scale = np.ones(nx + nu) if self._in_scale is None else self._in_scale[:nx + nu]
        self._jac_scale = torch.from_numpy(
            (scale[self._jac_cols] / np.sqrt(weight[self._jac_cols])).astype(np.float32))

    def _feature_jacobian(self, inp: torch.Tensor) -> torch.Tensor:
        """Penalised Jacobian (raw units, times the square root of each column's weight) of the
        hidden layers' output at the input rows ``inp`` (B, n_in): (B, n_hidden, c).
        """
        return input_jacobian(self._module[:-1], inp, self._jac_cols, self._jac_scale)

    def _input(self, x: np.ndarray, u: np.ndarray, t_s) -> torch.Tensor:
        """Network input rows as the torch module sees them (normalised if configured), float32."""
        inp = network_input(x, u, t_s, self._spec)
        if self._in_offset is not None:
            inp = (inp - self._in_offset) / self._in_scale
        return torch.from_numpy(np.ascontiguousarray(inp, dtype=np.float32))

    # --- accessors (config, spec, plant, buffer, n_samples, versions: LearnerState) ---------
    @property
    def module(self) -> torch.nn.Module:
        """The torch network (treat as read-only outside the learner). With
        ``normalize_inputs`` it acts on normalised inputs; :meth:`flat_params` and :meth:`predict`
        are in raw input coordinates.
        """
        return self._module

    def flat_params(self) -> np.ndarray:
        """All parameters as the flat float32 vector theta (n_params,) of the network on raw inputs
        (the input normalisation, if any, folded into layer 1).
        """
        flat = flatten_params(self._module, self._spec)
        if self._in_offset is None:
            return flat
        n_in, n_out = self._spec.layer_dims[0]
        w = flat[:n_in * n_out].astype(np.float64).reshape(n_out, n_in)
        b = flat[n_in * n_out:n_in * n_out + n_out].astype(np.float64)
        out = flat.copy()
        out[:n_in * n_out] = (w / self._in_scale[None, :]).reshape(-1)
        out[n_in * n_out:n_in * n_out + n_out] = b - w @ (self._in_offset / self._in_scale)
        return out

    def predict(self, x: np.ndarray, u: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
        """Current residual at (n, nx) states, (n, nu) inputs, (n,) times: shape (n, n_out) (or
        (n_out,)).
        """
        with torch.no_grad():
            return self._module(self._input(x, u, t_s)).numpy().astype(float)

    # --- verbs -------------------------------------------------------------------------------
    def initial_weight_sets(self, step: int = -1) -> list[WeightSet]:
        """Version-0 weight sets of both sets, fast first.

        ``step``: the newest sample index they stand for (-1: none). A learner whose first
        samples cannot exist (a measurement delay of d steps: samples 0..d-1 have no applied
        command) gives d - 1: an update after those samples would have had no data and left the
        initial network as it is.
        """
        flat = self.flat_params()
        return [WeightSet.from_params(self._spec, s, flat, 0, step, self._method.name) for s in SET_NAMES]

    def reservoir(self, k: int) -> Reservoir | None:
        """The reservoir of schedule ``k`` (None unless its batch mode is 'fifo_reservoir')."""
        return self._reservoirs[k]

    def add_transition(self, x_i: np.ndarray, u_i: np.ndarray, x_next: np.ndarray, t_i: float) -> int:
        """Insert sample (x_i (nx,), u_i (nu,), x_{i+1} (nx,)) observed at t_i (s); returns its index i.

        Raises:
            ValueError: on wrong shapes or non-finite values (nothing is inserted).
        """
        nx, nu = self._plant.nx, self._plant.nu
        x_i = np.asarray(x_i, dtype=float).reshape(-1)
        u_i = np.asarray(u_i, dtype=float).reshape(-1)
        x_next = np.asarray(x_next, dtype=float).reshape(-1)
        if x_i.size != nx or x_next.size != nx or u_i.size != nu:
            raise ValueError(f'transition needs x_i ({nx},), u_i ({nu},), x_next ({nx},); '
                             f'got {x_i.size}, {u_i.size}, {x_next.size}')
        if not (np.all(np.isfinite(x_i)) and np.all(np.isfinite(u_i)) and np.all(np.isfinite(x_next))):
            raise ValueError('transition has non-finite values; not inserted')
        target = sample_target(x_i, u_i, x_next, self._config.dt_s, self._plant, self._config.target)
        if not (np.all(np.isfinite(target)) and math.isfinite(t_i)):
            raise ValueError('transition has non-finite values; not inserted')
        i = self._buffer.add(x_i, u_i, float(t_i), target)
        for schedule, reservoir in zip(self._method.schedules, self._reservoirs):
            if reservoir is not None and i >= schedule.fifo_size:
                left = self._buffer.get(np.array([i - schedule.fifo_size]))  # it leaves the FIFO
                reservoir.offer(int(left.indices[0]), left.x[0], left.u[0], float(left.t_s[0]),
                                left.target[0])
        return i

    def update(self, i: int, step: int | None = None) -> list[WeightUpdate]:
        """Run the schedules due after sample ``i`` (which must be the newest sample), in order.

        ``step`` is the control step the sample belongs to (default ``i``). Schedules are due on the
        control step, so that a lost message (a sample never formed) does not shift the schedule
        against the controller's :func:`~t2s_common.core.methods.required_versions`.

        Returns one :class:`WeightUpdate` per schedule that ran (empty if none was due).
        """
        if i != self._buffer.n_added - 1:
            raise ValueError(f'update({i}) must follow the insertion of sample {i}; the newest sample '
                             f'is {self._buffer.n_added - 1}')
        step = i if step is None else int(step)
        return [self._run(k, schedule, step) for k, schedule in enumerate(self._method.schedules)
                if schedule.is_due(step)]

    # --- internals ---------------------------------------------------------------------------
    def _run(self, k: int, schedule: UpdateSchedule, i: int) -> WeightUpdate:
        t0 = time.perf_counter()
        if schedule.batch_mode == 'latest':
            batch = self._buffer.latest(schedule.batch_size)
        elif schedule.batch_mode == 'fifo_reservoir':
            batch = self._buffer.sample_fifo_reservoir(schedule.batch_size, self._rng,
                                                       schedule.fifo_size, self._reservoirs[k])
        else:
            batch = self._buffer.sample_uniform(schedule.batch_size, self._rng, schedule.recent_fraction)
        inp = self._input(batch.x, batch.u, batch.t_s)
        target = torch.from_numpy(batch.target.astype(np.float32))
        optimizer = self._optimizers[k]
        loss_before = math.nan
        model: torch.nn.Module = self._module
        raw = inp
        if self._closed_form[k]:
            # The hidden layers are frozen during this update: compute their output once, and the
            # output layer's gradient in closed form (no autograd graph: ~2x faster, same bits).
            with torch.no_grad():
                inp = self._module[:-1](inp)
                # mean_b |W K_b|^2 (K_b: the hidden output's weighted Jacobian) has the
                # gradient 2 W mean_b(K_b K_b^T) in the output weights W
                gram = None
                if self._penalised:
                    fj = self._feature_jacobian(raw)
                    gram = (2.0 / inp.shape[0]) * torch.einsum('bhc,bgc->hg', fj, fj)
            model = self._module[-1]
            inv_batch = torch.tensor(1.0 / inp.shape[0], dtype=torch.float32)
            for it in range(schedule.iterations):
                grads, loss = output_layer_grads(model, inp, target, inv_batch)
                if it == 0:
                    loss_before = float(loss)
                if gram is not None:
                    grads[0] = grads[0] + torch.mm(model.weight.detach(), gram)
                optimizer.step(grads)
        else:
            trained = self._schedule_names[k]
            for name, p in self._module.named_parameters():
                p.requires_grad_(name in trained)
            features = None
            if 'slow' not in schedule.sets:
                with torch.no_grad():
                    inp = self._module[:-1](inp)
                    features = self._feature_jacobian(raw) if self._penalised else None
                model = self._module[-1]
            for it in range(schedule.iterations):
                loss = _loss(model(inp), target)
                if it == 0:
                    loss_before = float(loss.detach())
                total = loss
                if self._penalised:
                    jac = torch.matmul(model.weight, features) if features is not None \
                        else input_jacobian(model, raw, self._jac_cols, self._jac_scale)
                    total = loss + jac.square().sum(dim=(1, 2)).mean()
                optimizer.step(list(torch.autograd.grad(total, optimizer.params)))
            for p in self._module.parameters():
                p.requires_grad_(True)
        with torch.no_grad():
            loss_after = float(_loss(model(inp), target))
        flat = self.flat_params()
        sets = []
        for s in schedule.sets:
            self._versions[s] += 1
            sets.append(WeightSet.from_params(self._spec, s, flat, self._versions[s], i, self._method.name))
        compute_ms = (time.perf_counter() - t0) * 1e3
        return WeightUpdate(schedule, i, tuple(sets), loss_before, loss_after, compute_ms, len(batch))

