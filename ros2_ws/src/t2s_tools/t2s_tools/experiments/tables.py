"""The paper's experiments as data: which episodes each table needs, the paper's numbers, and the
aggregation of per-episode results into tables (ROS-free; :mod:`t2s_tools.experiments.runner` runs
them, :mod:`t2s_tools.experiments.claims` checks the claims on them).

Tables:

* Table 1 - all methods, stabilization, linear and periodic.
* Table 2 - nominal, neural, t2s on circle and figure8, linear and periodic.
* Table 3 - nominal, neural, t2s on stabilization, periodic (A, T) sweep, polynomial, linear_step.
* payload (beyond the paper, scaled protocol only) - all methods, stabilization and circle.
* wind (3D quadrotor) - all methods, {hover, circle, figure8} x the wind scenarios {mwi, tii,
  combined}, lockstep; position and attitude error and deadline misses.
* wind_none (3D quadrotor) - the same methods and tasks without wind (motors and sensing as in the
  protocol): whether learning does harm where there is little to learn.
* wind_realtime (3D quadrotor) - all methods, circle under combined, realtime mode with the 20 ms
  deadline enforced and the learner on its own CPU: deadline misses per method.
* methods (both vehicles, a group of three tables) - every method the plant can fly
  (:func:`flown_methods`): ``methods_planar``, Table 1's conditions, scaled; ``methods_quad3d``,
  {circle, figure8} x {none, mwi, combined, strong}, lockstep; ``methods_realtime``, circle under
  combined, realtime, seeds 42-44 (:mod:`t2s_tools.experiments.methods_table` renders them).

Each table is a :class:`TableDef` (:data:`TABLE_DEFS`): its plant, methods, conditions, mode, default
seeds and what its cells report; one runner runs them all. A table over several plants or modes is
a group of such tables (:data:`TABLE_GROUPS`). The learned methods a table lists in
:attr:`TableDef.alone` run a second time with the controller's nominal fallback disabled (the
method alone, :attr:`EpisodeSpec.fallback`) and get a second row, ``<method> (alone)``, beside the
row behind the safety net. :mod:`t2s_tools.experiments.table_markdown` renders the cells.

The oracle runs in every cell as the attainable bound; the captured share of the attainable gain is
(ē_nominal − ē_method) / (ē_nominal − ē_oracle).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import numpy as np

from t2s_common.core.methods import (
    LEARNED_METHODS,
    METHODS,
    load_method,
    method_estimated_disturbance,
)
from t2s_tools.experiments.paper_values import paper_value

LEARNED_AND_NOMINAL = ('nominal', 'neural', 't2s_no_time', 't2s_one_scale', 't2s')
TABLE_METHODS = {
    '1': LEARNED_AND_NOMINAL + ('oracle',),
    '2': ('nominal', 'neural', 't2s', 'oracle'),
    '3': ('nominal', 'neural', 't2s', 'oracle'),
    'payload': LEARNED_AND_NOMINAL + ('oracle',),
}
TABLES = ('1', '2', '3', 'payload')
"""The planar plant's tables (the paper's); :data:`PLANT_TABLES` has every plant's."""
DEFAULT_PLANT = 'planar'
#: Periodic sweep of Table 3 under the paper protocol; ×100 under scaled.
TABLE3_PERIODIC = ((0.001, 2.0), (0.001, 4.0), (0.003, 2.0), (0.003, 4.0), (0.005, 2.0), (0.005, 4.0))
PROTOCOL_SCALE = {'paper': 1.0, 'scaled': 100.0}
#: The captured share is reported only where the oracle improves on nominal by more than this.
MIN_GAIN_FRACTION = 0.02


@dataclass(frozen=True)
class Condition:
    """One column of a table: task, disturbance and its overridden parameters."""

    task: str
    disturbance: str
    amplitude: float | None = None
    period_s: float | None = None

    @property
    def label(self) -> str:
        """Column label, e.g. ``stabilization/periodic(A=0.3,T=2)``."""
        extra = ''
        if self.amplitude is not None:
            extra = f'(A={self.amplitude:g},T={self.period_s:g})'
        return f'{self.task}/{self.disturbance}{extra}'


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the experiment."""

    table: str
    protocol: str
    method: str
    condition: Condition
    seed: int
    variant: str = ''
    """Method variant (a sweep's set of method overrides, see scripts/sweep.py); '' for the
    method as methods.yaml defines it."""
    plant: str = DEFAULT_PLANT
    """The vehicle (``run_stack.py --plant``); part of the key except for the default plant."""
    mode: str = 'lockstep'
    """``lockstep`` or ``realtime`` (``run_stack.py --mode``); part of the key if realtime."""
    fallback: bool = True
    """The controller's nominal fallback (its ``fallback_enabled``); False: the method alone, a
    degraded flight goes on with the learned weights. Part of the key (``-alone``) if False."""

    @property
    def key(self) -> str:
        """File-name-safe unique id."""
        return self.key_template.format(seed=self.seed)

    @property
    def key_template(self) -> str:
        """:attr:`key` with ``{seed}`` for the seed: the same for every seed of a group."""
        c = self.condition
        extra = '' if c.amplitude is None else f'-A{c.amplitude:g}-T{c.period_s:g}'
        parts = (self.variant, '' if self.plant == DEFAULT_PLANT else self.plant, self.protocol,
                 c.task, f'{c.disturbance}{extra}', self.method, '' if self.fallback else 'alone',
                 '' if self.mode == 'lockstep' else self.mode)
        return '-'.join(p for p in parts if p) + '-s{seed}'

    @property
    def group(self) -> tuple:
        """Everything but the seed: episodes with the same group can share one set of node
        processes (``run_stack.py --seeds``).
        """
        return (self.variant, self.protocol, self.method, self.condition, self.plant, self.mode,
                self.fallback)

    def run_stack_args(self) -> list[str]:
        """Arguments of scripts/run_stack.py for this episode (the plant is the run's setting,
        :attr:`t2s_tools.experiments.runner.RunSettings.plant`; a realtime episode gets
        :data:`REALTIME_NODE_PARAMS`, an episode of the method alone :data:`ALONE_NODE_PARAM`).
        """
        c = self.condition
        args = ['--method', self.method, '--task', c.task, '--disturbance', c.disturbance]
        if self.protocol:
            args += ['--protocol', self.protocol]
        args += ['--seed', str(self.seed)]
        if c.amplitude is not None:
            args += ['--A', repr(c.amplitude), '--period', repr(c.period_s)]
        if self.mode != 'lockstep':
            args += ['--mode', self.mode]
            for item in REALTIME_NODE_PARAMS:
                args += ['--node-param', item]
        if not self.fallback:
            args += ['--node-param', ALONE_NODE_PARAM]
        return args


def parse_seeds(text: str) -> list[int]:
    """``42-51`` or ``42,43,47`` (or a mix, ``42-44,47``) -> list of ints."""
    out = []
    for part in text.split(','):
        if '-' in part:
            lo, hi = part.split('-')
            out += list(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    return out


#: The wind scenarios of the 3D protocol and the 3D plant's tasks, as the wind tables run them.
WIND_SCENARIOS = ('mwi', 'tii', 'combined')
QUAD3D_TASKS = ('hover', 'circle', 'figure8')
#: Node parameters of a realtime episode (``run_stack.py --node-param``): the simulator, the
#: estimator and the controller on CPU 0 under SCHED_FIFO with locked memory, the learner on CPU 1
#: (a node without the permission logs a warning and runs unprivileged,
#: :mod:`t2s_common.ros.scheduling`; the estimator's are ignored where it does not run).
REALTIME_NODE_PARAMS = ('sim.cpu_mask=1', 'controller.cpu_mask=1', 'estimator.cpu_mask=1',
                        'learner.cpu_mask=2', 'sim.realtime_priority=50',
                        'estimator.realtime_priority=49', 'controller.realtime_priority=49',
                        'sim.lock_memory=true', 'controller.lock_memory=true',
                        'estimator.lock_memory=true')
#: Node parameter of an episode of the method alone (``run_stack.py --node-param``).
ALONE_NODE_PARAM = 'controller.fallback_enabled=false'


@dataclass(frozen=True)
class TableDef:
    """One table as data: what it runs and what its cells report."""

    name: str
    plant: str
    methods: tuple[str, ...]
    conditions: Callable[[str], list[Condition]]
    """protocol -> the table's columns."""
    protocols: tuple[str, ...] | None = None
    """The protocols the table runs under; ``None``: those asked for (the planar tables).
    ``('',)``: the plant's one protocol (no ``--protocol`` option)."""
    mode: str = 'lockstep'
    seeds: str = '42-51'
    """Default seeds."""
    ddof: int = 0
    """Delta degrees of freedom of the std over seeds (the planar tables: 0, as published)."""
    stem: str = ''
    """File name stem of its results (``<out>/<stem>.json`` and ``.md``)."""
    title: str = ''
    columns: tuple[str, ...] = ('position',)
    """What the Markdown shows: ``position`` (ē), ``attitude`` (time-mean SO(3) error and the
    commands' ``thrust_rate_rms``), ``misses`` (deadline misses), ``crashes`` (crashed episodes)."""
    alone: tuple[str, ...] = ()
    """Learned methods of :attr:`methods` also reported alone, their episodes run again with the
    nominal fallback disabled (a second row each; twice those methods' episodes)."""

    def __post_init__(self) -> None:
        wrong = [m for m in self.alone if m not in self.methods or m not in LEARNED_METHODS]
        if wrong:
            raise ValueError(f'TableDef {self.name}: alone {wrong} must be learned methods of the '
                             f'table (learned: {LEARNED_METHODS})')

    @property
    def rows(self) -> tuple[tuple[str, bool], ...]:
        """(method, fallback) of each row in order: a method of :attr:`alone` is followed by its
        row alone (fallback False).
        """
        return tuple(row for m in self.methods
                     for row in ((m, True),) + (((m, False),) if m in self.alone else ()))

    def protocols_for(self, asked: Iterable[str]) -> tuple[str, ...]:
        """The protocols this table runs under when ``asked`` are asked for."""
        return tuple(asked) if self.protocols is None else self.protocols

    def spec(self, protocol: str, method: str, condition: Condition, seed: int,
             fallback: bool = True) -> EpisodeSpec:
        """The episode of this table in one cell for one seed (``fallback`` False: alone)."""
        return EpisodeSpec(self.name, protocol, method, condition, seed, plant=self.plant,
                           mode=self.mode, fallback=fallback)


def _planar_conditions(table: str) -> Callable[[str], list[Condition]]:
    def of(protocol: str) -> list[Condition]:
        if table == '1':
            return [Condition('stabilization', 'linear'), Condition('stabilization', 'periodic')]
        if table == '2':
            return [Condition(task, d) for d in ('linear', 'periodic') for task in ('circle', 'figure8')]
        if table == '3':
            scale = PROTOCOL_SCALE[protocol]
            out = [Condition('stabilization', 'periodic', round(a * scale, 10), t)
                   for a, t in TABLE3_PERIODIC]
            return out + [Condition('stabilization', 'polynomial'), Condition('stabilization', 'linear_step')]
        return [] if protocol != 'scaled' else [Condition('stabilization', 'payload'),
                                                Condition('circle', 'payload')]
    return of


_ALL_METHODS = LEARNED_AND_NOMINAL + ('oracle',)
#: The tables whose learned methods are also reported alone by default (payload is not).
ALONE_TABLES = ('1', '2', '3', 'wind', 'wind_none', 'wind_realtime')


def _learned(methods: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(m for m in methods if m in LEARNED_METHODS)


#: What the 3D tables share: the plant's one protocol, ddof 1, the 3D figures, the rows alone.
_3D = dict(protocols=('',), ddof=1, columns=('position', 'attitude', 'misses'),
           alone=_learned(_ALL_METHODS))
TABLE_DEFS: dict[str, TableDef] = {
    **{t: TableDef(t, DEFAULT_PLANT, TABLE_METHODS[t], _planar_conditions(t), stem=f'table{t}',
                   title=f'Table {t}',
                   alone=_learned(TABLE_METHODS[t]) if t in ALONE_TABLES else ())
       for t in TABLES},
    'wind': TableDef('wind', 'quad3d', _ALL_METHODS,
                     lambda _p: [Condition(t, d) for t in QUAD3D_TASKS for d in WIND_SCENARIOS],
                     stem='quad3d_wind', title='3D quadrotor: wind', **_3D),
    'wind_none': TableDef('wind_none', 'quad3d', _ALL_METHODS,
                          lambda _p: [Condition(t, 'none') for t in QUAD3D_TASKS],
                          stem='quad3d_wind_none', title='3D quadrotor: no wind', **_3D),
    'wind_realtime': TableDef('wind_realtime', 'quad3d', _ALL_METHODS,
                              lambda _p: [Condition('circle', 'combined')], mode='realtime',
                              seeds='42-44', stem='quad3d_wind_realtime',
                              title='3D quadrotor: realtime (20 ms deadline)', **_3D),
}


def flown_methods(plant: str, methods: Iterable[str] = METHODS) -> tuple[str, ...]:
    """The methods of ``methods`` that ``plant`` can fly: one that holds the estimator's
    disturbance estimate needs a plant whose model can hold it
    (:func:`~t2s_common.core.methods.method_estimated_disturbance`; the planar plant's cannot).
    """
    def flies(method: str) -> bool:
        if not load_method(method).estimated_disturbance:   # (an unknown method raises)
            return True
        try:
            return method_estimated_disturbance(method, plant)
        except ValueError:   # the plant's model cannot hold the estimate
            return False
    return tuple(m for m in methods if flies(m))


#: The methods table's 3D wind scenarios: none, the protocol's mwi and combined, and strong.
METHODS_WIND_SCENARIOS = ('none', 'mwi', 'combined', 'strong')
_PLANAR_FLOWN, _QUAD3D_FLOWN = flown_methods(DEFAULT_PLANT), flown_methods('quad3d')
_METHODS_3D = dict(_3D, columns=_3D['columns'] + ('crashes',), alone=_learned(_QUAD3D_FLOWN))
TABLE_DEFS.update({
    'methods_planar': TableDef('methods_planar', DEFAULT_PLANT, _PLANAR_FLOWN,
                               _planar_conditions('1'), protocols=('scaled',), ddof=1,
                               stem='methods_planar', title='Methods: planar (scaled protocol)',
                               columns=('position', 'misses', 'crashes'),
                               alone=_learned(_PLANAR_FLOWN)),
    'methods_quad3d': TableDef('methods_quad3d', 'quad3d', _QUAD3D_FLOWN,
                               lambda _p: [Condition(t, d) for t in ('circle', 'figure8')
                                           for d in METHODS_WIND_SCENARIOS],
                               stem='methods_quad3d', title='Methods: 3D quadrotor', **_METHODS_3D),
    'methods_realtime': TableDef('methods_realtime', 'quad3d', _QUAD3D_FLOWN,
                                 lambda _p: [Condition('circle', 'combined')], mode='realtime',
                                 seeds='42-44', stem='methods_quad3d_realtime',
                                 title='Methods: 3D quadrotor, realtime (20 ms deadline)',
                                 **_METHODS_3D),
})
#: Tables run and shown together under one name (``run_experiment.py --table <name>``: those of
#: ``--plant``); their parts are not among a plant's tables (``--table all``).
TABLE_GROUPS: dict[str, tuple[str, ...]] = {
    'methods': ('methods_planar', 'methods_quad3d', 'methods_realtime')}
TABLE_METHODS.update({name: d.methods for name, d in TABLE_DEFS.items()})
#: Every plant's tables (``run_experiment.py --table all`` runs those of ``--plant``).
PLANT_TABLES: dict[str, tuple[str, ...]] = {}
for _name, _def in TABLE_DEFS.items():
    if not any(_name in parts for parts in TABLE_GROUPS.values()):
        PLANT_TABLES[_def.plant] = PLANT_TABLES.get(_def.plant, ()) + (_name,)


def tables_of(name: str, plant: str) -> tuple[str, ...]:
    """The tables ``name`` runs for ``plant``: ``all``, its tables (:data:`PLANT_TABLES`); a group,
    its parts of that plant (:data:`TABLE_GROUPS`); a table, itself.
    """
    if name == 'all':
        return PLANT_TABLES[plant]
    if name in TABLE_GROUPS:
        return tuple(t for t in TABLE_GROUPS[name] if TABLE_DEFS[t].plant == plant)
    return (table_def(name).name,)


def table_def(table: str) -> TableDef:
    """The definition of ``table`` (ValueError naming the tables for an unknown one)."""
    try:
        return TABLE_DEFS[table]
    except KeyError:
        raise ValueError(f'unknown table {table!r}; expected one of {tuple(TABLE_DEFS)}') from None


def plant_protocol(plant: str, asked: str) -> str:
    """The protocol an episode of ``plant`` runs under when ``asked`` is asked for (the planar
    plant's are scaled and paper; a plant with one protocol gives '', as its tables do).
    """
    tdef = TABLE_DEFS[PLANT_TABLES[plant][0]]
    return tdef.protocols_for((asked,))[0]


def conditions(table: str, protocol: str) -> list[Condition]:
    """Columns of ``table`` under ``protocol`` (payload exists only under scaled)."""
    return table_def(table).conditions(protocol)


def episodes(tables: Iterable[str], protocols: Iterable[str], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """Every episode the tables need, the rows alone included (a condition shared by two tables
    runs once per table); a table with its own protocols (:attr:`TableDef.protocols`) ignores
    ``protocols``.
    """
    out = []
    seeds = list(seeds)
    protocols = list(protocols)
    for table in tables:
        tdef = table_def(table)
        for protocol in tdef.protocols_for(protocols):
            for cond in tdef.conditions(protocol):
                for method, fallback in tdef.rows:
                    for seed in seeds:
                        out.append(tdef.spec(protocol, method, cond, seed, fallback))
    return out


@dataclass
class Cell:
    """Aggregate of one (protocol, condition, method) over seeds."""

    protocol: str
    condition: str
    method: str
    errors: list[float]
    seeds: list[int]
    missing_seeds: list[int]
    mean: float
    std: float
    paper_mean: float | None
    paper_std: float | None
    captured_share: float | None
    attitude_errors: list[float] = field(default_factory=list)
    """Per seed (of :attr:`seeds`): time-mean SO(3) attitude error, rad (empty: not recorded)."""
    attitude_mean: float | None = None
    attitude_std: float | None = None
    deadline_misses: list[int] = field(default_factory=list)
    """Per seed (of :attr:`seeds`): steps taken without their command (empty: not recorded)."""
    misses_total: int | None = None
    thrust_rates: list[float] = field(default_factory=list)
    """Per seed (of :attr:`seeds`): ``thrust_rate_rms`` of the applied commands (empty: not
    recorded)."""
    thrust_rate_mean: float | None = None
    crashed_seeds: list[int] = field(default_factory=list)
    """Seeds whose episode ended in a crash: their figures are those up to the crash."""
    fallback_steps: list[int] = field(default_factory=list)
    """Per seed (of :attr:`seeds`): control steps flown on the nominal model by the safety
    fallback (empty: not recorded for every seed)."""
    fallback_steps_total: int | None = None
    """Sum of :attr:`fallback_steps` (None: not recorded for every seed)."""
    ddof: int = 0
    """Delta degrees of freedom of :attr:`std` and :attr:`attitude_std`."""
    fallback: bool = True
    """The episodes flew with the nominal fallback enabled; False: the method alone."""
    degradations: list[int] = field(default_factory=list)
    """Per seed (of :attr:`seeds`): times the flight degraded with learned weights in use - each
    a switch to the fallback, or, alone, a degradation flown through (empty: not recorded)."""
    degradations_total: int | None = None
    """Sum of :attr:`degradations` (None: not recorded for every seed)."""

    @property
    def row(self) -> str:
        """Row label: the method, ``<method> (alone)`` with the fallback disabled."""
        return self.method if self.fallback else f'{self.method} (alone)'

    def to_dict(self) -> dict:
        return asdict(self)


def _std(values: list[float], ddof: int) -> float:
    """Std of ``values`` with ``ddof`` (NaN where there are too few values for it)."""
    return float(np.std(values, ddof=ddof)) if len(values) > ddof else math.nan


def aggregate(table: str, protocol: str, results: dict[str, dict], seeds: list[int]) -> list[Cell]:
    """Cells of ``table`` under ``protocol`` from per-episode results {EpisodeSpec.key: result}.

    A cell with a missing or failed seed keeps ``mean = nan`` and lists the missing seeds: a failed
    episode is never silently dropped from a mean. The attitude error and deadline misses are
    aggregated where every seed's result has them (``mean_attitude_error_rad``,
    ``deadline_misses``, ``thrust_rate_rms``). A crashed episode counts with its figures up to the
    crash and is named in :attr:`Cell.crashed_seeds`. A row alone (:attr:`TableDef.rows`) is a cell
    of its own (:attr:`Cell.fallback` False); its captured share is against the same nominal and
    oracle.
    """
    tdef = table_def(table)
    cells = []
    for col, cond in enumerate(tdef.conditions(protocol)):
        means = {}
        for method, on in tdef.rows:
            errs, atts, misses, have, missing = [], [], [], [], []
            rates, crashed, fallback, degraded = [], [], [], []
            for seed in seeds:
                res = results.get(tdef.spec(protocol, method, cond, seed, on).key)
                if res is None or not math.isfinite(res.get('mean_error', math.nan)):
                    missing.append(seed)
                    continue
                errs.append(float(res['mean_error']))
                have.append(seed)
                att = res.get('mean_attitude_error_rad')
                atts.append(math.nan if att is None else float(att))
                miss = res.get('deadline_misses')
                misses.append(-1 if miss is None else int(miss))
                rate = res.get('thrust_rate_rms')
                rates.append(math.nan if rate is None else float(rate))
                if res.get('crashed'):
                    crashed.append(seed)
                steps = res.get('fallback_steps')
                fallback.append(-1 if steps is None else int(steps))
                times = res.get('degradations')
                degraded.append(-1 if times is None else int(times))
            complete = bool(errs) and not missing
            mean = float(np.mean(errs)) if complete else math.nan
            std = _std(errs, tdef.ddof) if complete else math.nan
            att_ok = complete and all(math.isfinite(a) for a in atts)
            miss_ok = complete and all(m >= 0 for m in misses)
            rate_ok = complete and all(math.isfinite(r) for r in rates)
            fallback_ok = complete and all(f >= 0 for f in fallback)
            degraded_ok = complete and all(d >= 0 for d in degraded)
            if on:
                means[method] = mean
            paper = paper_value(table, col, method)
            cells.append(Cell(protocol, cond.label, method, errs, have, missing, mean, std,
                              paper[0] if paper else None, paper[1] if paper else None, None,
                              attitude_errors=atts if att_ok else [],
                              attitude_mean=float(np.mean(atts)) if att_ok else None,
                              attitude_std=_std(atts, tdef.ddof) if att_ok else None,
                              deadline_misses=misses if miss_ok else [],
                              misses_total=int(sum(misses)) if miss_ok else None,
                              thrust_rates=rates if rate_ok else [],
                              thrust_rate_mean=float(np.mean(rates)) if rate_ok else None,
                              crashed_seeds=crashed,
                              fallback_steps=fallback if fallback_ok else [],
                              fallback_steps_total=int(sum(fallback)) if fallback_ok else None,
                              ddof=tdef.ddof, fallback=on,
                              degradations=degraded if degraded_ok else [],
                              degradations_total=int(sum(degraded)) if degraded_ok else None))
        nom, orc = means.get('nominal', math.nan), means.get('oracle', math.nan)
        gain = nom - orc
        for cell in cells[-len(tdef.rows):]:
            # A share of a gain within seed noise says nothing: only where the oracle gains > 2 %.
            if math.isfinite(cell.mean) and math.isfinite(gain) and gain > MIN_GAIN_FRACTION * nom:
                cell.captured_share = (nom - cell.mean) / gain
    return cells
