"""The methods (docs/design.md) as named parameter sets (``config/methods.yaml``), and the lockstep
update timing of Algorithm 1.

Lockstep semantics: sample i = (x_i, u_i, x_{i+1}) exists once state i+1 has been observed. After
sample i is inserted, each schedule (in order: fast before slow) with ``i % every_steps == 0`` runs
on samples 0..i; its result is used by the controller from control step i+1 on. Each parameter set
('fast', 'slow') has its own version counter, 0 for the initial weights; an update touching both
sets increments both.

The methods are parameter sets shared by every plant; :func:`load_method` with a ``plant`` gives the
network the plant's input and output sizes (:meth:`NetworkSpec.with_plant`) and applies that
plant's entry of the ``plant_overrides`` section of methods.yaml (e.g. the 3D quadrotor's schedule).
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from t2s_common.core.config import load_yaml
from t2s_common.core.network import SET_NAMES, NetworkSpec, feature_fields
from t2s_common.plants import Plant, as_plant, get_plant

#: Method names: the five of the paper, the oracle, the disturbance observer, the random
#: Fourier feature model adapted every step (SSI-MPC), then the spatio-temporal sparse GP (STGP-MPC).
METHODS: tuple[str, ...] = ('nominal', 'neural', 't2s_no_time', 't2s_one_scale', 't2s', 'oracle',
                            'dob', 'ssi', 'stgp')
#: The methods that learn a residual online (the others: the bounds and the disturbance observer).
LEARNED_METHODS: tuple[str, ...] = ('neural', 't2s_no_time', 't2s_one_scale', 't2s', 'ssi', 'stgp')
#: Trainers of a learned method (:attr:`MethodConfig.trainer`): the optimizer steps of the
#: schedules, or the Kalman-updated spatio-temporal GP (:mod:`t2s_learner.stgp_learner`).
TRAINERS: tuple[str, ...] = ('gradient', 'stgp')
#: Keys of a method's ``gp`` settings (the stgp trainer's :class:`t2s_learner.stgp.StgpConfig`
#: fields that the network does not give).
GP_KEYS: tuple[str, ...] = ('temporal_length_scale_s', 'output_variances', 'noise_variance',
                            'sobol_seed', 'input_low', 'input_high', 'jitter')
#: Batch selection modes of an update.
BATCH_MODES: tuple[str, ...] = ('latest', 'uniform', 'fifo_reservoir')
#: Optimizers of an update (:func:`t2s_learner.optim.make_optimizer`).
OPTIMIZERS: tuple[str, ...] = ('adam', 'sgd')
#: Residual target definitions (:attr:`MethodConfig.target`, :func:`t2s_learner.learner.sample_target`).
TARGET_MODES: tuple[str, str] = ('finite_difference', 'rk4')
METHODS_FILE = 'methods.yaml'
#: Environment variable naming a methods.yaml read instead of the package's (the episodes of a
#: sweep's method variant; unset: the package's file).
METHODS_FILE_ENV = 'T2S_METHODS_FILE'


@dataclass(frozen=True)
class UpdateSchedule:
    """One periodic learner update (a row of Algorithm 1)."""

    sets: tuple[str, ...]
    """Parameter sets trained: ('fast',), ('slow',) or ('fast', 'slow') for all parameters."""
    every_steps: int
    """Period in control steps: runs after sample i when ``i % every_steps == 0``."""
    batch_size: int
    """Batch size B (capped by the number of samples in the buffer)."""
    batch_mode: str
    """'latest' (the newest B samples), 'uniform' (uniform without replacement over the buffer) or
    'fifo_reservoir' (half the batch drawn from the newest ``fifo_size`` samples, half from a
    reservoir of ``reservoir_size`` older ones kept by reservoir sampling; see
    :class:`t2s_learner.buffers.Reservoir`)."""
    lr: float
    """Learning rate of the optimizer."""
    iterations: int
    """Optimizer steps per update, all on the same batch."""
    recent_fraction: float = 0.0
    """'uniform' only: share of the batch that is the newest samples, the rest drawn uniformly
    without replacement from the older ones (0: plain uniform; see docs/learning_investigation.md)."""
    fifo_size: int = 0
    """'fifo_reservoir' only: number of newest samples that form the FIFO of recent data."""
    reservoir_size: int = 0
    """'fifo_reservoir' only: number of older samples (those that left the FIFO) kept in the
    reservoir, each of them equally likely."""
    optimizer: str = 'adam'
    """'adam' (torch's defaults) or 'sgd' (a plain gradient step ``theta <- theta - lr * grad`` of
    the loss: on a batch of one, the sum over the outputs of the squared errors)."""

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f'UpdateSchedule.optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}')
        sets = (self.sets,) if isinstance(self.sets, str) else tuple(self.sets)
        if not sets or len(set(sets)) != len(sets) or any(s not in SET_NAMES for s in sets):
            raise ValueError(f'UpdateSchedule.sets must be distinct names from {SET_NAMES}, got {self.sets!r}')
        object.__setattr__(self, 'sets', tuple(s for s in SET_NAMES if s in sets))  # canonical order
        for name in ('every_steps', 'batch_size', 'iterations'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f'UpdateSchedule.{name} must be an integer >= 1, got {value!r}')
        if self.batch_mode not in BATCH_MODES:
            raise ValueError(f'UpdateSchedule.batch_mode must be one of {BATCH_MODES}, got {self.batch_mode!r}')
        try:
            lr = float(self.lr)
        except (TypeError, ValueError):
            lr = math.nan
        if isinstance(self.lr, bool) or not (math.isfinite(lr) and lr > 0.0):
            raise ValueError(f'UpdateSchedule.lr must be a finite number > 0, got {self.lr!r}')
        object.__setattr__(self, 'lr', lr)
        try:
            frac = float(self.recent_fraction)
        except (TypeError, ValueError):
            frac = math.nan
        if isinstance(self.recent_fraction, bool) or not 0.0 <= frac < 1.0:
            raise ValueError(f'UpdateSchedule.recent_fraction must be in [0, 1), got {self.recent_fraction!r}')
        if frac > 0.0 and self.batch_mode != 'uniform':
            raise ValueError("UpdateSchedule.recent_fraction applies to batch_mode 'uniform' only")
        object.__setattr__(self, 'recent_fraction', frac)
        reservoir = self.batch_mode == 'fifo_reservoir'
        for name in ('fifo_size', 'reservoir_size'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (1 if reservoir else 0):
                raise ValueError(f'UpdateSchedule.{name} must be an integer >= 1 with batch_mode '
                                 f"'fifo_reservoir' (else 0), got {value!r}")
            if value and not reservoir:
                raise ValueError(f"UpdateSchedule.{name} applies to batch_mode 'fifo_reservoir' only")

    @property
    def key(self) -> str:
        """Selector of this schedule in overrides: 'fast', 'slow' or 'fast+slow'."""
        return '+'.join(self.sets)

    def is_due(self, sample_index: int) -> bool:
        """Whether this update runs right after sample ``sample_index`` was inserted."""
        return sample_index >= 0 and sample_index % self.every_steps == 0

    def count_before(self, step: int) -> int:
        """Number of these updates usable at control step ``step`` (those after samples 0..step-1)."""
        return 0 if step <= 0 else (step - 1) // self.every_steps + 1

    def last_before(self, step: int) -> int:
        """Sample after which the newest of these updates usable at control step ``step`` ran
        (-1: none yet).
        """
        return -1 if step <= 0 else ((step - 1) // self.every_steps) * self.every_steps


@dataclass(frozen=True)
class MethodConfig:
    """A named method: residual network (if any), update schedules, the disturbance the MPC
    holds (the truth, the estimate or none).
    """

    name: str
    """Method name (a key of methods.yaml)."""
    network: NetworkSpec | None
    """Residual network, or None for no residual (nominal, oracle)."""
    schedules: tuple[UpdateSchedule, ...]
    """Learner updates, applied in this order when several are due after the same sample."""
    oracle: bool
    """The MPC model includes the true deterministic disturbance (and mass): the bound on what a residual can give."""
    zero_output_init: bool
    """Zero the output layer at initialisation (initial residual exactly 0)."""
    jacobian_penalty: float = 0.0
    """Weight of the learner's penalty on the residual's state Jacobian, ``mean ||dr/dx||_F^2``
    (raw units) in every update's loss; 0: none (docs/performance.md, conditioning)."""
    input_jacobian_penalty: float = 0.0
    """Weight of the same penalty on the residual's input Jacobian ``||dr/du||_F^2``; 0: none."""
    estimated_disturbance: bool = False
    """The MPC model holds the estimator's disturbance estimate over its horizon (offset-free
    MPC on a disturbance observer): the oracle's model, fed the estimate instead of the truth."""
    target: str = 'rk4'
    """Residual target of the learner's samples (:data:`TARGET_MODES`,
    :func:`t2s_learner.learner.sample_target`): 'rk4' (the one-step prediction error of the nominal
    RK4 step with the applied command, as an acceleration) or 'finite_difference'."""

    trainer: str = 'gradient'
    """How the learner trains the network (:data:`TRAINERS`): 'gradient' (the schedules' optimizer
    steps on batches) or 'stgp' (a Kalman-updated sparse GP whose posterior mean is the rbf
    network; the schedules only say when its weights are published)."""
    gp: tuple[tuple[str, Any], ...] = ()
    """The stgp trainer's settings as ``(key, value)`` pairs (keys: :data:`GP_KEYS`); lists are
    stored as tuples."""

    def __post_init__(self) -> None:
        if self.trainer not in TRAINERS:
            raise ValueError(f'method {self.name!r}: trainer must be one of {TRAINERS}, got {self.trainer!r}')
        gp = dict(self.gp)
        _check_keys(f'gp of method {self.name!r}', gp, GP_KEYS)
        object.__setattr__(self, 'gp', tuple(
            (k, tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in sorted(gp.items())))
        if self.trainer == 'stgp' and (self.network is None or self.network.features != 'rbf'):
            raise ValueError(f'method {self.name!r}: the stgp trainer needs an rbf network')
        if self.target not in TARGET_MODES:
            raise ValueError(f'method {self.name!r}: target must be one of {TARGET_MODES}, '
                             f'got {self.target!r}')
        object.__setattr__(self, 'schedules', tuple(self.schedules))
        for key in ('jacobian_penalty', 'input_jacobian_penalty'):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'method {self.name!r}: {key} must be a number >= 0, got {value!r}')
            object.__setattr__(self, key, float(value))
        object.__setattr__(self, 'oracle', bool(self.oracle))
        object.__setattr__(self, 'zero_output_init', bool(self.zero_output_init))
        object.__setattr__(self, 'estimated_disturbance', bool(self.estimated_disturbance))
        if self.oracle and self.estimated_disturbance:
            raise ValueError(f'method {self.name!r} holds either the true disturbance (oracle) or '
                             'the estimated one (estimated_disturbance), not both')
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f'MethodConfig.name must be a non-empty string, got {self.name!r}')
        if self.schedules and self.network is None:
            raise ValueError(f'method {self.name!r} has update schedules but no network')
        keys = [s.key for s in self.schedules]
        if len(set(keys)) != len(keys):
            raise ValueError(f'method {self.name!r} has two schedules for the same sets: {keys}')
        if self.network is not None and self.network.is_feature_model \
                and any('slow' in s.sets for s in self.schedules):
            raise ValueError(f'method {self.name!r}: the features of a {self.network.features} '
                             'network are fixed; only the fast set (its output layer) is trained')

    @property
    def learns(self) -> bool:
        """Whether the method has a network that is trained online."""
        return self.network is not None and bool(self.schedules)

    def due_schedules(self, sample_index: int) -> list[UpdateSchedule]:
        """The schedules that run after sample ``sample_index``, in order."""
        return [s for s in self.schedules if s.is_due(sample_index)]


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------
def config_dir() -> Path:
    """Directory holding methods.yaml: the package source tree (source or editable install), else
    the colcon share directory.
    """
    source = Path(__file__).resolve().parents[2] / 'config'
    if (source / METHODS_FILE).is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory('t2s_common')) / 'config'
        if (share / METHODS_FILE).is_file():
            return share
    except Exception:  # ament_index missing or package not installed: report below
        pass
    raise FileNotFoundError(f'{METHODS_FILE} not found next to the package ({source}) nor in the '
                            't2s_common share directory')


def _read_doc(path: str | Path | None) -> dict[str, Any]:
    if path is None and os.environ.get(METHODS_FILE_ENV):
        path = os.environ[METHODS_FILE_ENV]
    path = Path(path) if path is not None else config_dir() / METHODS_FILE
    with open(path, encoding='utf-8') as f:
        doc = load_yaml(f)
    if not isinstance(doc, dict) or not isinstance(doc.get('methods'), dict):
        raise ValueError(f'{path}: expected a mapping with a "methods" mapping')
    plants = doc.get(PLANT_OVERRIDES)
    if plants is not None and not (isinstance(plants, dict) and all(
            isinstance(v, dict) and all(isinstance(m, dict) for m in v.values())
            for v in plants.values())):
        raise ValueError(f'{path}: "{PLANT_OVERRIDES}" must map plant names to mappings of '
                         'method overrides')
    return doc


def _read_methods(path: str | Path | None) -> dict[str, Any]:
    return _read_doc(path)['methods']


def _expand_dotted(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """{'a.b': 1, 'a': {'c': 2}} -> {'a': {'b': 1, 'c': 2}}."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = str(key).split('.')
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f'override {key!r} conflicts with another override')
        if isinstance(value, Mapping):
            value = _expand_dotted(value)
            existing = node.get(parts[-1])
            if isinstance(existing, dict):
                existing.update(value)
                continue
        node[parts[-1]] = value
    return out


def _check_keys(where: str, given: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(f'{where}: unknown key(s) {unknown}; allowed: {list(allowed)}')


_METHOD_KEYS = ('network', 'schedules', 'oracle', 'zero_output_init', 'jacobian_penalty',
                'input_jacobian_penalty', 'estimated_disturbance', 'target', 'trainer', 'gp')
_NETWORK_KEYS = ('hidden', 'use_time', 'embed_dim', 'n_out', 'features', 'length_scale')
_SCHEDULE_KEYS = ('sets', 'every_steps', 'batch_size', 'batch_mode', 'lr', 'iterations')
#: Schedule keys that may be omitted (the field's default applies).
_OPTIONAL_SCHEDULE_KEYS = ('recent_fraction', 'fifo_size', 'reservoir_size', 'optimizer')
#: Section of methods.yaml with per-plant overrides: ``plant_overrides: {<plant>: {<method>:
#: overrides}}``, each in the format of :func:`load_method`'s ``overrides``.
PLANT_OVERRIDES = 'plant_overrides'


def _apply_overrides(name: str, raw: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    raw = copy.deepcopy(raw)
    ov = _expand_dotted(overrides)
    _check_keys(f'overrides of method {name!r}', ov, _METHOD_KEYS)
    for key in ('oracle', 'zero_output_init', 'jacobian_penalty', 'input_jacobian_penalty',
                'estimated_disturbance', 'target', 'trainer'):
        if key in ov:
            raw[key] = ov[key]
    if 'gp' in ov:
        if not isinstance(ov['gp'], Mapping):
            raise ValueError(f'gp override of method {name!r} must be a mapping')
        _check_keys(f'gp overrides of method {name!r}', ov['gp'], GP_KEYS)
        raw['gp'] = {**(raw.get('gp') or {}), **ov['gp']}
    if 'network' in ov:
        if ov['network'] is None or raw.get('network') is None:
            raw['network'] = ov['network']
        else:
            _check_keys(f'network overrides of method {name!r}', ov['network'], _NETWORK_KEYS)
            raw['network'] = {**raw['network'], **ov['network']}
    if 'schedules' in ov:
        sched = ov['schedules']
        if isinstance(sched, (list, tuple)):
            raw['schedules'] = list(sched)
        elif isinstance(sched, Mapping):
            current = [dict(s) for s in raw.get('schedules') or []]
            keys = ['+'.join(s for s in SET_NAMES if s in c.get('sets', ())) for c in current]
            for sel, patch in sched.items():
                sel_s = str(sel)
                if sel_s.isdigit() and int(sel_s) < len(current):
                    idx = int(sel_s)
                elif sel_s in keys:
                    idx = keys.index(sel_s)
                else:
                    raise ValueError(f'method {name!r} has no schedule {sel!r}; select by index '
                                     f'0..{len(current) - 1} or by sets {keys}')
                if not isinstance(patch, Mapping):
                    raise ValueError(f'override of schedule {sel!r} of method {name!r} must be a mapping')
                _check_keys(f'schedule {sel!r} overrides of method {name!r}', patch,
                    _SCHEDULE_KEYS + _OPTIONAL_SCHEDULE_KEYS)
                current[idx].update(patch)
            raw['schedules'] = current
        else:
            raise ValueError(f'schedules override of method {name!r} must be a list or a mapping')
    return raw


def method_from_dict(name: str, raw: Mapping[str, Any],
                     plant: Plant | str | None = None) -> MethodConfig:
    """Build a :class:`MethodConfig` from one ``methods.<name>`` mapping of methods.yaml; its network
    has the sizes of ``plant`` (:func:`~t2s_common.plants.as_plant`: None is the default plant)
    where the mapping does not give them.
    """
    _check_keys(f'method {name!r}', raw, _METHOD_KEYS)
    net_raw = raw.get('network')
    network = None
    if net_raw is not None:
        if not isinstance(net_raw, Mapping):
            raise ValueError(f'network of method {name!r} must be a mapping or null')
        _check_keys(f'network of method {name!r}', net_raw, _NETWORK_KEYS)
        sizes = _plant_sizes(as_plant(plant))
        if net_raw.get('features', 'mlp') != 'mlp':
            sizes.update(feature_fields(as_plant(plant)))
        try:
            network = NetworkSpec(**{**sizes, **net_raw})
        except TypeError as err:
            raise ValueError(f'network of method {name!r}: {err}') from None
    schedules = []
    for k, s in enumerate(raw.get('schedules') or []):
        if not isinstance(s, Mapping):
            raise ValueError(f'schedule {k} of method {name!r} must be a mapping')
        _check_keys(f'schedule {k} of method {name!r}', s, _SCHEDULE_KEYS + _OPTIONAL_SCHEDULE_KEYS)
        missing = sorted(set(_SCHEDULE_KEYS) - set(s))
        if missing:
            raise ValueError(f'schedule {k} of method {name!r} misses {missing}')
        schedules.append(UpdateSchedule(**s))
    return MethodConfig(name=name, network=network, schedules=tuple(schedules),
                        oracle=raw.get('oracle', False), zero_output_init=raw.get('zero_output_init', False),
                        jacobian_penalty=raw.get('jacobian_penalty', 0.0),
                        input_jacobian_penalty=raw.get('input_jacobian_penalty', 0.0),
                        estimated_disturbance=raw.get('estimated_disturbance', False),
                        target=raw.get('target', 'rk4'), trainer=raw.get('trainer', 'gradient'),
                        gp=tuple((raw.get('gp') or {}).items()))


def _plant_sizes(plant: Plant) -> dict[str, int]:
    """The network sizes of ``plant`` (:meth:`NetworkSpec.for_plant`)."""
    return {'n_out': len(plant.residual_idx), 'nx': plant.nx, 'nu': plant.nu}


def load_method(name: str, overrides: Mapping[str, Any] | None = None,
                path: str | Path | None = None, plant: Plant | str | None = None) -> MethodConfig:
    """Load method ``name`` from methods.yaml, with optional layered overrides.

    Layers, each over the previous: the ``methods.<name>`` entry, the plant's entry
    ``plant_overrides.<plant>.<name>`` (if ``plant`` is given and the file has one), ``overrides``;
    then, with a ``plant``, the network takes the plant's sizes (:meth:`NetworkSpec.with_plant`:
    inputs ``[x (nx), u (nu), psi]``, one output per residual index). Without a plant the network
    has the sizes of the default plant (:func:`~t2s_common.plants.as_plant` of None).

    Args:
        name: one of :data:`METHODS` (or another method defined in the file at ``path``).
        overrides: nested or dotted keys over the YAML entry, e.g. ``{'network.hidden': [32, 32]}``,
            ``{'schedules': {'fast': {'lr': 1e-3}, 'slow': {'lr': 1e-2}}}`` (schedules selected by
            their sets 'fast' / 'slow' / 'fast+slow' or by index; a list replaces all schedules).
        path: methods.yaml to read instead of the package's (default: the file named by
            :data:`METHODS_FILE_ENV` if it is set, else the package's).
        plant: a :class:`t2s_common.plants.Plant` or its registry name (``planar`` gives the same
            method as ``None``).

    Raises:
        ValueError: unknown method, unknown override key, or invalid value.
    """
    doc = _read_doc(path)
    methods = doc['methods']
    if name not in methods:
        raise ValueError(f'unknown method {name!r}; known methods: {sorted(methods)}')
    raw = methods[name] or {}
    if plant is not None:
        if isinstance(plant, str):
            plant = get_plant(plant)
        plant_overrides = (doc.get(PLANT_OVERRIDES) or {}).get(plant.name, {}).get(name)
        if plant_overrides:
            raw = _apply_overrides(name, raw, plant_overrides)
    if overrides:
        raw = _apply_overrides(name, raw, overrides)
    method = method_from_dict(name, raw, plant)
    if plant is None or method.network is None:
        return method
    return dataclasses.replace(method, network=method.network.with_plant(plant))


def required_versions(method: MethodConfig | str, step: int) -> dict[str, int]:
    """Version of each weight set the controller must be using at control step ``step`` (>= 0).

    Under the lockstep semantics the updates after samples 0..step-1 have arrived. Methods
    without a network have no weight sets and give ``{}``.
    """
    if isinstance(method, str):
        method = load_method(method)
    if isinstance(step, bool) or int(step) != step or step < 0:
        raise ValueError(f'control step must be an integer >= 0, got {step!r}')
    if method.network is None:
        return {}
    versions = {s: 0 for s in SET_NAMES}
    for schedule in method.schedules:
        n = schedule.count_before(int(step))
        for s in schedule.sets:
            versions[s] += n
    return versions


def required_steps(method: MethodConfig | str, step: int) -> dict[str, int]:
    """Newest sample each weight set must have been trained through at control step ``step``
    (-1: the initial network), the lockstep semantics of :func:`required_versions` by data rather
    than by count - what a learner that missed an update (a lost sample) still satisfies.
    """
    if isinstance(method, str):
        method = load_method(method)
    required_versions(method, step)  # the same argument checks
    if method.network is None:
        return {}
    steps = {s: -1 for s in SET_NAMES}
    for schedule in method.schedules:
        for s in schedule.sets:
            steps[s] = max(steps[s], schedule.last_before(int(step)))
    return steps


def method_estimated_disturbance(method: str, plant: Plant | str) -> bool:
    """Whether the controller of ``method`` holds the estimator's disturbance estimate (it takes
    the estimator's wrench topic); ValueError if ``plant`` (or its registry name) cannot
    (:meth:`~t2s_common.plants.Plant.estimated_disturbance`).
    """
    if not load_method(method).estimated_disturbance:
        return False
    plant = get_plant(plant) if isinstance(plant, str) else plant
    plant.estimated_disturbance([0.0] * len(plant.residual_idx))
    return True
