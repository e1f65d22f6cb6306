r"""Sweeps: a grid of method overrides × conditions × seeds, ranked by the mean captured share.

    python scripts/sweep.py --methods t2s --set schedules.fast.iterations=5,10,20 \
        --set schedules.fast.lr=1e-3,1e-2 --seeds 42-44               # 6 variants, reference loop
    python scripts/sweep.py --methods t2s neural --through stack --backend ray --address auto
    python scripts/sweep.py --plant quad3d --methods t2s --set schedules.slow.batch_size=64,128 \
        --seeds 42-43                                    # the 3D quadrotor, its own conditions

``--plant`` chooses the vehicle: its conditions by default (``Plant.sweep_conditions``), its entry of
methods.yaml's ``plant_overrides`` under the swept overrides, and its wind scenarios as
disturbances (the 3D quadrotor has one protocol; ``--protocol`` applies to the planar plant).

``--set KEY=V1,V2,...`` is a dotted method override (:func:`t2s_common.core.methods.load_method`)
with the values to try, read as one YAML flow sequence (``network.hidden=[32, 32],[64, 64]`` is two
values). The grid is every combination of the values of every ``--set``. An override applies to
every swept method that has that key; a method without it (e.g. a 'fast' schedule override on
neural) runs unchanged - once, shared by the variants it is the same in - and is marked so.

Each (variant, method) runs every condition and seed, and so do nominal and oracle as they are
(the bounds of the captured share: (ē_nominal − ē) / (ē_nominal − ē_oracle) per condition, where
the oracle gains more than 2 % over nominal). ``--through reference`` runs the ROS-free reference
loop (:func:`t2s_tools.experiments.reference_loop.run_episode`, the same cores and numbers as a
lockstep run of the stack, about a second per episode); ``--through stack`` runs the episodes
through the stack exactly as run_experiment.py does (recorded, ē from the log; the variant's
methods.yaml is written to ``<out>/variants/``), with the same backends. Writes ``<out>/sweep.json``
and ``<out>/sweep.md``: one row per (variant, method), best first; a row with a failed episode is
shown incomplete and ranked last, never averaged without it. ``--alone`` flies the swept methods
with the controller's nominal fallback disabled (the method alone), through either path. Each row
also sums its episodes' fallback steps, failed solves, gate refusals and crashes (an end other
than ``duration_reached``) and averages their thrust_rate_rms. The reference loop stores each
episode as it finishes and a rerun reuses those still current (``--force`` redoes them), so a
sweep cut off resumes (:mod:`t2s_tools.experiments.sweep_reference`).

The tuning screen: ``--candidates FILE`` instead of ``--set``: a fixed number of candidates per
method (:mod:`t2s_tools.experiments.screen`), all on the same conditions and seeds; ``--rule
clean_error`` chooses per method the clean row (0 fallback steps, 0 failed solves, no crash on
every episode) of the lowest mean ē, or says "none clean" (docs/quad3d.md, "The tuning screen")::

    python scripts/sweep.py --plant quad3d --candidates ros2_ws/src/t2s_tools/config/screen_quad3d.yaml \
        --methods ssi stgp dob --conditions circle/combined --seeds 100-104 --duration 40 \
        --rule clean_error --jobs 2 --out runs/screen
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import yaml

from t2s_common.core.methods import METHODS_FILE, PLANT_OVERRIDES, config_dir, load_method
from t2s_common.plants import get_plant
from t2s_tools.experiments import provenance, screen
from t2s_tools.experiments.cli import add_backend_args, backend_from_args, print_failures, settings_from_args
from t2s_tools.experiments.dispatch import run_specs
from t2s_tools.experiments.reference_loop import protocol_sim_config
from t2s_tools.experiments.runner import Progress
from t2s_tools.experiments.sweep_reference import reference_episode, run_reference  # noqa: F401 - part of the sweep's API
from t2s_tools.experiments.tables import (
    DEFAULT_PLANT,
    MIN_GAIN_FRACTION,
    Condition,
    EpisodeSpec,
    parse_seeds,
    plant_protocol,
)

#: The bounds every sweep runs as they are.
BOUNDS = ('nominal', 'oracle')


def _yaml_value(value):
    if isinstance(value, str):  # YAML 1.1 reads '1e-3' as a string
        try:
            return float(value)
        except ValueError:
            return value
    return value


def parse_grid(items: list[str]) -> dict[str, list]:
    """``['a.b=1,2', 'c=[1, 2]']`` -> ``{'a.b': [1, 2], 'c': [[1, 2]]}`` (values: one YAML flow
    sequence).
    """
    out: dict[str, list] = {}
    for item in items:
        key, sep, text = item.partition('=')
        if not sep or not key.strip() or not text.strip():
            raise ValueError(f'--set needs KEY=VALUE[,VALUE...], got {item!r}')
        try:
            values = yaml.safe_load(f'[{text}]')
        except yaml.YAMLError as exc:
            raise ValueError(f'--set {item!r}: not a YAML value list ({exc})') from None
        if key.strip() in out:
            raise ValueError(f'--set {key.strip()!r} given twice')
        out[key.strip()] = [_yaml_value(v) for v in values]
    return out


def grid_points(grid: dict[str, list]) -> list[dict[str, object]]:
    """Every combination of the values of ``grid`` (one empty point for an empty grid)."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def method_overrides(name: str, overrides: dict[str, object],
                     plant: str | None = None) -> dict[str, object]:
    """The part of ``overrides`` that ``name`` (for ``plant``: its ``plant_overrides`` applied
    first) has (raises ValueError for an invalid value of a key it has).
    """
    load = partial(load_method, plant=plant)
    try:
        load(name, overrides or None)
        return dict(overrides)
    except ValueError:
        pass
    kept = {}
    for key, value in overrides.items():
        try:
            load(name, {key: value})
        except ValueError as exc:
            if 'has no schedule' in str(exc) or 'unknown' in str(exc):
                continue               # not a key of this method
            raise                      # a key it has, with an invalid value
        kept[key] = value
    load(name, kept or None)
    return kept


def variant_id(name: str, kept: dict[str, object], estimator: dict | None = None) -> str:
    """Stable id of method ``name`` with overrides ``kept`` and ``estimator`` overrides ('' without
    either).
    """
    if not kept and not estimator:
        return ''
    doc = {'method': name, 'overrides': kept, **({'estimator': estimator} if estimator else {})}
    text = json.dumps(doc, sort_keys=True)
    return 'v' + hashlib.sha1(text.encode()).hexdigest()[:8]


def method_entry(method) -> dict:
    """A :class:`~t2s_common.core.methods.MethodConfig` as its methods.yaml entry."""
    net = method.network
    features = {} if net is None or not net.is_feature_model else {
        'features': net.features, 'length_scale': net.length_scale}
    return {'network': None if net is None else {'hidden': list(net.hidden), 'use_time': net.use_time,
                                                 'embed_dim': net.embed_dim, 'n_out': net.n_out,
                                                 **features},
            'schedules': [{'sets': list(s.sets), 'every_steps': s.every_steps,
                           'batch_size': s.batch_size, 'batch_mode': s.batch_mode, 'lr': s.lr,
                           'iterations': s.iterations, 'recent_fraction': s.recent_fraction,
                           **({'fifo_size': s.fifo_size, 'reservoir_size': s.reservoir_size}
                              if s.batch_mode == 'fifo_reservoir' else {}),
                           **({'optimizer': s.optimizer} if s.optimizer != 'adam' else {})}
                          for s in method.schedules],
            'oracle': method.oracle, 'zero_output_init': method.zero_output_init,
            'jacobian_penalty': method.jacobian_penalty,
            'input_jacobian_penalty': method.input_jacobian_penalty,
            **({'estimated_disturbance': True} if method.estimated_disturbance else {}),
            **({'target': method.target} if method.target != 'rk4' else {}),
            **({'trainer': method.trainer} if method.trainer != 'gradient' else {}),
            **({'gp': {k: list(v) if isinstance(v, tuple) else v for k, v in method.gp}}
               if method.gp else {})}


def variant_methods_yaml(name: str, kept: dict[str, object], plant: str | None = None) -> str:
    """The package's methods.yaml with method ``name`` replaced by its overridden entry (with
    ``plant``: its ``plant_overrides`` entry applied under the overrides, and removed from the
    file's ``plant_overrides``; the other plants' and methods' entries stay).
    """
    doc = yaml.safe_load((config_dir() / METHODS_FILE).read_text())
    doc['methods'][name] = method_entry(load_method(name, kept, plant=plant))
    out = {'methods': doc['methods']}
    if plant is not None and doc.get(PLANT_OVERRIDES):
        plants = {p: {m: v for m, v in entry.items() if not (p == plant and m == name)}
                  for p, entry in doc[PLANT_OVERRIDES].items()}
        out[PLANT_OVERRIDES] = {p: entry for p, entry in plants.items() if entry}
    header = f'# methods.yaml of a sweep: {name} with {json.dumps(kept, sort_keys=True)}\n'
    return header + yaml.safe_dump(out, sort_keys=False)


@dataclass(frozen=True)
class Entry:
    """One swept (variant, method): the overrides it runs with."""

    label: str
    """The grid point, e.g. ``schedules.fast.iterations=5``; 'as defined' for none."""
    method: str
    overrides: dict
    """The overrides the method has (the rest of the grid point does not apply to it)."""
    variant: str
    partial: bool
    """Part of the grid point did not apply to this method."""
    estimator: dict = field(default_factory=dict)
    """Estimator overrides (a screen's candidate, :mod:`t2s_tools.experiments.screen`)."""


def entries(methods: list[str], grid: dict[str, list], plant: str | None = None) -> list[Entry]:
    """Every (grid point, method) of the sweep (validated; for ``plant``, see
    :func:`method_overrides`).
    """
    out = []
    for point in grid_points(grid):
        label = ' '.join(f'{k}={json.dumps(v)}' for k, v in point.items()) or 'as defined'
        for name in methods:
            kept = method_overrides(name, point, plant)
            out.append(Entry(label, name, kept, variant_id(name, kept), len(kept) < len(point)))
    return out


def candidate_entries(path: str | Path, plant: str, methods: list[str] | None = None) -> list[Entry]:
    """The entries of a candidates file (:func:`t2s_tools.experiments.screen.read_candidates`),
    of ``methods`` only if given (each must be in the file).
    """
    cands = screen.read_candidates(path, plant, BOUNDS,
                                   protocol_sim_config(get_plant(plant), 1.0).control_dt_s)
    missing = sorted(set(methods or ()) - {c.method for c in cands})
    if missing:
        raise ValueError(f'{path}: no candidates for {missing}')
    return [Entry(c.name, c.method, c.overrides, variant_id(c.method, c.overrides, c.estimator),
                  False, c.estimator) for c in cands if methods is None or c.method in methods]


def sweep_specs(items: list[Entry], conditions: list[Condition], seeds: list[int],
                protocol: str, plant: str = DEFAULT_PLANT, fallback: bool = True) -> list[EpisodeSpec]:
    """The episodes of the sweep, the bounds included (duplicates once); ``fallback`` False: the
    swept methods alone (:attr:`EpisodeSpec.fallback`; the bounds learn nothing and fly as they are).
    """
    specs: dict[str, EpisodeSpec] = {}
    runs = {(e.method, e.variant, fallback) for e in items} | {(b, '', True) for b in BOUNDS}
    for method, variant, on in sorted(runs):
        for cond in conditions:
            for seed in seeds:
                spec = EpisodeSpec('sweep', protocol, method, cond, seed, variant=variant,
                                   plant=plant, fallback=on)
                specs.setdefault(spec.key, spec)
    return list(specs.values())


# -- the table ----------------------------------------------------------------------------------
def rank(items: list[Entry], conditions: list[Condition], seeds: list[int], protocol: str,
         results: dict[str, dict], plant: str = DEFAULT_PLANT, fallback: bool = True,
         rule: str = 'share', max_thrust_rate_rms: float | None = None) -> list[dict]:
    """One row per entry: ē and captured share per condition, their means, and the safety figures
    over its episodes (:func:`t2s_tools.experiments.screen.row_figures`; per episode in the
    condition's ``episodes``); best first, then the bounds (nominal, oracle; ``bound`` True, not
    ranked). ``fallback``: that of the entries' episodes (:func:`sweep_specs`). ``rule``: 'share'
    (by the mean captured share) or 'clean_error' (:func:`~t2s_tools.experiments.screen.clean_error_rank`,
    with ``max_thrust_rate_rms``, its bound on the commands' chatter).
    """
    def mean_error(method: str, variant: str, cond: Condition,
                   on: bool = True) -> tuple[float, list[float], list[dict | None]]:
        errs, got = [], []
        for seed in seeds:
            res = results.get(EpisodeSpec('sweep', protocol, method, cond, seed, variant=variant,
                                          plant=plant, fallback=on).key)
            errs.append(float(res['mean_error']) if res and res.get('ok') else math.nan)
            got.append(res)
        ok = errs and all(math.isfinite(e) for e in errs)
        return (sum(errs) / len(errs) if ok else math.nan), errs, got

    rows = []
    listed = items + [Entry('as defined', b, {}, '', False) for b in BOUNDS]
    for i, entry in enumerate(listed):
        per, episodes = {}, []
        for cond in conditions:
            label = f'{cond.task}/{cond.disturbance}'
            ours, errs, got = mean_error(entry.method, entry.variant, cond,
                                         fallback or i >= len(items))
            nom, *_ = mean_error('nominal', '', cond)
            orc, *_ = mean_error('oracle', '', cond)
            gain = nom - orc
            share = ((nom - ours) / gain if all(map(math.isfinite, (ours, gain)))
                     and gain > MIN_GAIN_FRACTION * nom else None)
            per[label] = {'mean_error': ours, 'errors': errs, 'captured_share': share,
                          'episodes': [{'seed': s, **screen.episode_figures(r)}
                                       for s, r in zip(seeds, got)]}
            episodes += got
        complete = all(math.isfinite(v['mean_error']) for v in per.values())
        shares = [v['captured_share'] for v in per.values() if v['captured_share'] is not None]
        rows.append({**asdict(entry), 'bound': i >= len(items),
                     'conditions': per, 'complete': complete,
                     'mean_error': (sum(v['mean_error'] for v in per.values()) / len(per)
                                    if complete else math.nan),
                     'mean_captured_share': sum(shares) / len(shares) if complete and shares else None,
                     **screen.row_figures(episodes)})
    if rule == 'clean_error':
        return screen.clean_error_rank(rows[:len(items)], max_thrust_rate_rms) + rows[len(items):]
    if rule != 'share':
        raise ValueError(f'rule must be one of {screen.RULES}, got {rule!r}')
    ranked = sorted(rows[:len(items)], key=lambda r: (
        not r['complete'], r['mean_captured_share'] is None, -(r['mean_captured_share'] or 0.0),
        r['mean_error']))
    return ranked + rows[len(items):]


#: The safety columns of the table: (row key, header).
FIGURE_COLUMNS = (('fallback_steps', 'fallback steps'), ('failed_solves', 'failed solves'),
                  ('gate_refusals', 'gate refusals'), ('crashes', 'crashes'),
                  ('thrust_rate_rms', 'thrust rate rms'))


def _figure(value) -> str:
    return 'n/a' if value is None else (f'{value:.4f}' if isinstance(value, float) else str(value))


def markdown(rows: list[dict], seeds: list[int], protocol: str, through: str,
             plant: str = DEFAULT_PLANT, alone: bool = False, rule: str = 'share') -> str:
    """The ranked table as Markdown (``alone``: the swept methods flew with the fallback disabled;
    ``rule``: the ranking of ``rows``, see :func:`rank`).
    """
    conds = list(rows[0]['conditions']) if rows else []
    by_rule = rule == 'clean_error'
    head = ('| rank | method | overrides | mean share | mean ē | ' + ' | '.join(conds) + ' | '
            + ' | '.join(h for _, h in FIGURE_COLUMNS) + ' |' + (' clean_error |' if by_rule else ''))
    lines = [head, '|' + '---|' * (5 + len(conds) + len(FIGURE_COLUMNS) + by_rule)]
    for i, r in enumerate(rows, 1):
        share = (f'{100 * r["mean_captured_share"]:.0f} %' if r['mean_captured_share'] is not None
                 else ('incomplete' if not r['complete'] else 'n/a'))
        over = r['label'] + (' (partly n/a)' if r['partial'] else '')
        cells = []
        for c in conds:
            v = r['conditions'][c]
            if not math.isfinite(v['mean_error']):
                cells.append('incomplete')
                continue
            cells.append(f'{v["mean_error"]:.5f}' + (f' ({100 * v["captured_share"]:.0f} %)'
                                                     if v['captured_share'] is not None else ''))
        mean = f'{r["mean_error"]:.5f}' if math.isfinite(r['mean_error']) else 'incomplete'
        place = '(bound)' if r['bound'] else str(i)
        cells += [_figure(r.get(k)) for k, _ in FIGURE_COLUMNS]
        if by_rule:
            cells.append('' if r['bound'] else screen.rule_cell(r))
        lines.append(f'| {place} | {r["method"]} | {over} | {share} | {mean} | ' + ' | '.join(cells) + ' |')
    where = f'{protocol} protocol' if protocol else f'the {plant} protocol'
    ranking = ('Ranked per method by the clean_error rule: the rows with 0 fallback steps, 0 failed '
               'solves and no crash in every episode (with --max-thrust-rate-rms: each condition\'s mean '
               'thrust_rate_rms within it) by the lowest mean ē, then the others.'
               if by_rule else 'Ranked by the mean captured share over conditions.')
    note = (f'\nPlant {plant}, seeds {seeds}, {where}, through the {through}. Cells: mean ē over seeds '
            '(captured share of the nominal→oracle gain, where the oracle gains > 2 %); the counts '
            'are summed over the episodes, thrust rate rms averaged. ' + ranking
            + (' The swept methods flew alone: the nominal fallback disabled.' if alone else '')
            + '\n')
    extra = screen.choices_markdown(screen.choices(rows)) if by_rule else ''
    return '### Sweep\n\n' + '\n'.join(lines) + '\n' + note + extra


def main(argv: list[str] | None = None) -> int:
    """scripts/sweep.py."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--methods', nargs='+', default=None,
                    help="the swept methods (default: t2s; with --candidates: the file's)")
    ap.add_argument('--set', dest='grid', action='append', default=[], metavar='KEY=V1,V2,...')
    ap.add_argument('--candidates', default=None, metavar='FILE',
                    help='a screen: the candidates of each method (t2s_tools.experiments.screen)')
    ap.add_argument('--rule', choices=screen.RULES, default='share',
                    help='share: rank by the mean captured share; clean_error: per method, the '
                         'clean rows by the lowest mean ē first, the chosen one marked')
    ap.add_argument('--max-thrust-rate-rms', type=float, default=None, metavar='BOUND',
                    help="clean_error: a row is clean only if each condition's mean "
                         'thrust_rate_rms is within BOUND (the 3D commands\' smoothness target: 0.07)')
    ap.add_argument('--conditions', nargs='+', default=None,
                    help='task/disturbance pairs (default: the plant\'s, Plant.sweep_conditions)')
    ap.add_argument('--seeds', default='42-44')
    ap.add_argument('--protocol', choices=('scaled', 'paper'), default='scaled',
                    help='the planar protocol (the 3D quadrotor has one)')
    ap.add_argument('--through', choices=('reference', 'stack'), default='reference')
    ap.add_argument('--alone', action='store_true',
                    help='fly the swept methods with the controller\'s nominal fallback disabled')
    ap.add_argument('--out', default='runs/sweep', help='where the table, variants and logs go')
    ap.add_argument('--json', action='store_true', help='print one JSON line per episode too')
    add_backend_args(ap)
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
        given = args.conditions if args.conditions is not None else list(get_plant(args.plant).sweep_conditions)
        conds = [tuple(c.split('/')) for c in given]
        if any(len(c) != 2 for c in conds):
            raise ValueError(f'conditions must be task/disturbance, got {given}')
        conditions = [Condition(t, d) for t, d in conds]
        if args.candidates is not None:
            if args.grid:
                raise ValueError('--candidates and --set exclude each other')
            items = candidate_entries(args.candidates, args.plant, args.methods)
            if args.through == 'stack' and any(e.estimator for e in items):
                raise ValueError('estimator overrides of candidates run through the reference loop '
                                 'only')
        else:
            items = entries(args.methods or ['t2s'], parse_grid(args.grid), args.plant)
    except ValueError as exc:
        print(f'sweep.py: {exc}', file=sys.stderr)
        return 2
    protocol = plant_protocol(args.plant, args.protocol)
    specs = sweep_specs(items, conditions, seeds, protocol, args.plant, fallback=not args.alone)
    overrides = {e.variant: (e.overrides, e.estimator) for e in items}
    backend = backend_from_args(args)
    out = Path(args.out)
    print(f'{len(items)} (variant, method) entries, {len(specs)} episodes through the {args.through}',
          file=sys.stderr, flush=True)
    if args.through == 'stack':
        variants = {e.variant: variant_methods_yaml(e.method, e.overrides, args.plant)
                    for e in items if e.variant}
        progress = run_specs(specs, out, settings_from_args(args, variants), backend, force=args.force)
    else:
        progress = Progress(len(specs))
        run_reference(specs, overrides, args.duration, backend, progress, out, args.force)
    if args.json:
        for spec in specs:
            print(json.dumps(progress.results[spec.key]))
    rows = rank(items, conditions, seeds, protocol, progress.results, args.plant,
                fallback=not args.alone, rule=args.rule,
                max_thrust_rate_rms=args.max_thrust_rate_rms)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'sweep.json').write_text(json.dumps({'plant': args.plant, 'seeds': seeds, 'protocol': protocol,
                                                'through': args.through, 'duration_s': args.duration,
                                                'fallback_enabled': not args.alone,
                                                'candidates': args.candidates, 'rule': args.rule,
                                                'max_thrust_rate_rms': args.max_thrust_rate_rms,
                                                'commit': provenance.commit(),
                                                **({'choices': screen.choices(rows)}
                                                   if args.rule == 'clean_error' else {}),
                                                'rows': rows}, indent=1))
    text = markdown(rows, seeds, protocol,
                    'reference loop' if args.through == 'reference' else 'stack', args.plant,
                    alone=args.alone, rule=args.rule)
    (out / 'sweep.md').write_text(text)
    print(text)
    print_failures(progress)
    return 1 if progress.failed else 0
