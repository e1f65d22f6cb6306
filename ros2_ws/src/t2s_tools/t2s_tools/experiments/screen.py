r"""The tuning screen of :mod:`t2s_tools.experiments.sweep`: a file of candidates per method, the
safety figures of a sweep's rows, and the ``clean_error`` rule that chooses one candidate per method.

A candidates file (``sweep.py --candidates FILE``, e.g. ``t2s_tools/config/screen_quad3d.yaml``)::

    <method>:                         # a method of methods.yaml, not a bound (nominal, oracle)
      <candidate>:                    # a short name: the row's label
        method: {<overrides>}         # load_method overrides (dotted or nested), over the plant's
        estimator: {<overrides>}      # EstimatorConfig fields over the plant's estimator defaults

Every method has the same number of candidates (the same budget); two candidates of a method
never coincide. The ``clean_error`` rule: a row is clean if each of its episodes finished
(``duration_reached``) with 0 fallback steps and 0 failed solves and, with a bound on the commands'
chatter (``sweep.py --max-thrust-rate-rms``), its mean ``thrust_rate_rms`` in every condition is
within it; the chosen row of a method is its clean row of the lowest mean ē; a method without a
clean row has none chosen.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

from t2s_common.core.methods import MethodConfig, load_method
from t2s_common.plants import Plant, as_plant
from t2s_controller.estimator import EstimatorConfig, estimator_config_for

#: The parts of one candidate.
CANDIDATE_KEYS = ('method', 'estimator')
#: The estimator fields a candidate may set (the control period is the protocol's).
ESTIMATOR_KEYS = tuple(f.name for f in dataclasses.fields(EstimatorConfig) if f.name != 'dt_s')
#: The rankings of a sweep: by the mean captured share, or by the rule of this module.
RULES = ('share', 'clean_error')
#: The episode's end that is no crash.
FINISHED = 'duration_reached'
#: The safety counts a row sums over its episodes.
COUNTS = ('fallback_steps', 'failed_solves', 'gate_refusals')


@dataclass(frozen=True)
class Candidate:
    """One candidate of one method."""

    method: str
    name: str
    overrides: dict
    """:func:`~t2s_common.core.methods.load_method` overrides."""
    estimator: dict
    """:class:`~t2s_controller.estimator.EstimatorConfig` fields over the plant's defaults."""


def flies_on_estimator(plant: Plant, method: MethodConfig) -> bool:
    """True if an episode of ``method`` on ``plant`` runs the estimator (the plant's default
    estimator, or a method that holds its disturbance estimate).
    """
    return plant.default_estimator == 'ekf' or method.estimated_disturbance


def estimator_for(plant: Plant, dt_s: float, overrides: Mapping | None = None) -> EstimatorConfig:
    """The plant's estimator at ``dt_s`` with a candidate's ``overrides`` (ValueError for a key
    that is not one of :data:`ESTIMATOR_KEYS` or a value of the wrong size).
    """
    unknown = sorted(set(overrides or {}) - set(ESTIMATOR_KEYS))
    if unknown:
        raise ValueError(f'unknown estimator key(s) {unknown}; allowed: {list(ESTIMATOR_KEYS)}')
    return estimator_config_for(plant, dt_s, **{k: tuple(v) if isinstance(v, list) else v
                                                for k, v in (overrides or {}).items()})


def parse_candidates(doc: object, plant: Plant | str | None, bounds: Iterable[str] = (),
                     dt_s: float = 0.02) -> list[Candidate]:
    """The candidates of a candidates file's document, validated for ``plant``: every method known
    and not one of ``bounds``, every key known, every override valid, the same number of
    candidates per method, no two alike (ValueError naming the problem).
    """
    plant = as_plant(plant)
    if not isinstance(doc, Mapping) or not doc:
        raise ValueError('candidates: expected a mapping {method: {candidate: {...}}}')
    out: list[Candidate] = []
    counts: dict[str, int] = {}
    for method, cands in doc.items():
        where = f'candidates of {method!r}'
        if method in bounds:
            raise ValueError(f'{where}: {method!r} is a bound, run as it is; it takes no candidates')
        try:
            load_method(method, plant=plant)
        except ValueError as exc:
            raise ValueError(f'candidates: {exc}') from None
        if not isinstance(cands, Mapping) or not cands:
            raise ValueError(f'{where}: expected a mapping {{candidate: {{method: ..., estimator: '
                             '...}}}} with at least one candidate')
        seen: dict[str, str] = {}
        for name, body in cands.items():
            here = f'candidate {name!r} of {method!r}'
            body = {} if body is None else body
            if not isinstance(body, Mapping):
                raise ValueError(f'{here}: expected a mapping with keys {list(CANDIDATE_KEYS)}')
            unknown = sorted(set(body) - set(CANDIDATE_KEYS))
            if unknown:
                raise ValueError(f'{here}: unknown key(s) {unknown}; allowed: {list(CANDIDATE_KEYS)}')
            over, est = dict(body.get('method') or {}), dict(body.get('estimator') or {})
            try:
                loaded = load_method(method, over or None, plant=plant)
                if est:
                    if not flies_on_estimator(plant, loaded):
                        raise ValueError(f'its episodes fly without an estimator on {plant.name}')
                    estimator_for(plant, dt_s, est)
            except ValueError as exc:
                raise ValueError(f'{here}: {exc}') from None
            same = repr((loaded, sorted(est.items())))
            if same in seen:
                raise ValueError(f'{here}: the same as candidate {seen[same]!r}')
            seen[same] = str(name)
            out.append(Candidate(str(method), str(name), over, est))
        counts[str(method)] = len(cands)
    if len(set(counts.values())) > 1:
        raise ValueError(f'candidates: every method needs the same number of candidates, got {counts}')
    return out


def read_candidates(path: str | Path, plant: Plant | str | None, bounds: Iterable[str] = (),
                    dt_s: float = 0.02) -> list[Candidate]:
    """:func:`parse_candidates` of the YAML file at ``path``."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f'{path}: not YAML ({exc})') from None
    try:
        return parse_candidates(doc, plant, bounds, dt_s)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from None


# -- the rows' safety figures and the rule -------------------------------------------------------
def episode_figures(res: dict | None) -> dict:
    """The safety figures of one episode's result (None where the result does not carry one)."""
    res = res or {}
    reason = res.get('reason')
    return {**{k: res.get(k) for k in COUNTS},
            'crash': None if reason is None else reason != FINISHED,
            'reason': reason, 'thrust_rate_rms': res.get('thrust_rate_rms')}


def row_figures(results: Iterable[dict | None]) -> dict:
    """A row's figures over its episodes: the :data:`COUNTS` and the crashes summed, the mean
    ``thrust_rate_rms`` (None where an episode lacks one).
    """
    figs = [episode_figures(r) for r in results]

    def total(key: str) -> int | None:
        values = [f[key] for f in figs]
        return None if not figs or any(v is None for v in values) else int(sum(values))

    rates = [f['thrust_rate_rms'] for f in figs]
    ok = figs and all(v is not None and math.isfinite(v) for v in rates)
    return {**{k: total(k) for k in COUNTS}, 'crashes': total('crash'),
            'thrust_rate_rms': sum(rates) / len(rates) if ok else None}


def dirty_reasons(row: dict, max_thrust_rate_rms: float | None = None) -> list[str]:
    """Why ``row`` is not clean under the ``clean_error`` rule ([] if it is); ``max_thrust_rate_rms``:
    the bound on each condition's mean ``thrust_rate_rms`` (None: none).
    """
    if not row['complete']:
        return ['incomplete']
    out = []
    for key, label in (('fallback_steps', 'fallback steps'), ('failed_solves', 'failed solves'),
                       ('crashes', 'crashes')):
        value = row.get(key)
        if value is None:
            out.append(f'{label} unknown')
        elif value:
            out.append(f'{value} {label}')
    if max_thrust_rate_rms is not None:
        for label, cond in row.get('conditions', {}).items():
            rates = [e.get('thrust_rate_rms') for e in cond.get('episodes', [])]
            if not rates or any(r is None or not math.isfinite(r) for r in rates):
                out.append(f'thrust_rate_rms unknown in {label}')
            elif sum(rates) / len(rates) > max_thrust_rate_rms:
                out.append(f'thrust_rate_rms {sum(rates) / len(rates):.4f} > {max_thrust_rate_rms} '
                           f'in {label}')
    return out


def clean_error_rank(rows: list[dict], max_thrust_rate_rms: float | None = None) -> list[dict]:
    """The swept rows (bounds excluded) by the ``clean_error`` rule: per method in their order of
    appearance, its clean rows by the lowest mean ē, then the others by mean ē; each row gets
    ``dirty`` (its :func:`dirty_reasons`) and ``chosen`` (the first row of its method, if clean).
    """
    ranked = []
    for method in dict.fromkeys(r['method'] for r in rows):
        own = [{**r, 'dirty': dirty_reasons(r, max_thrust_rate_rms)} for r in rows
               if r['method'] == method]
        own.sort(key=lambda r: (bool(r['dirty']), r['mean_error'] if math.isfinite(r['mean_error'])
                                else math.inf))
        ranked += [{**r, 'chosen': i == 0 and not r['dirty']} for i, r in enumerate(own)]
    return ranked


def choices(rows: list[dict]) -> dict[str, str | None]:
    """Method -> the label of its chosen row (None: none clean), of rows ranked by
    :func:`clean_error_rank` (the bounds, without ``chosen``, are skipped).
    """
    out: dict[str, str | None] = {}
    for r in rows:
        if 'chosen' in r:
            out.setdefault(r['method'], None)
            if r['chosen']:
                out[r['method']] = r['label']
    return out


def rule_cell(row: dict) -> str:
    """The ``clean_error`` column of a row: chosen, clean, or dirty and why."""
    if row.get('chosen'):
        return '**chosen**'
    return 'dirty: ' + ', '.join(row['dirty']) if row.get('dirty') else 'clean'


def choices_markdown(choices: dict[str, str | None]) -> str:
    """The choice of every method, as Markdown lines."""
    lines = ['', '| method | chosen by clean_error |', '|---|---|']
    lines += [f'| {m} | {c if c is not None else "none clean"} |' for m, c in choices.items()]
    return '\n'.join(lines) + '\n'
