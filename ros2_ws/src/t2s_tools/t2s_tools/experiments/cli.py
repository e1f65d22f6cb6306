"""Command lines of scripts/run_experiment.py and scripts/sweep.py (the scripts only call these)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from t2s_common.plants import PLANTS
from t2s_tools.experiments import provenance
from t2s_tools.experiments.dispatch import run_specs
from t2s_tools.experiments.methods_table import PARTS as METHODS_PARTS
from t2s_tools.experiments.methods_table import write_document as write_methods_document
from t2s_tools.experiments.runner import (
    Backend,
    Progress,
    RunSettings,
    driver_env,
    paths,
    stored_result,
)
from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import (
    PLANT_TABLES,
    TABLE_DEFS,
    TABLE_GROUPS,
    TABLES,
    EpisodeSpec,
    aggregate,
    episodes,
    parse_seeds,
    tables_of,
)
from t2s_tools.figures.experiment import make_figures, make_table_figures

#: CPUs a Ray task asks for by default: one lockstep episode (simulator, controller, learner,
#: recorder and run_stack, which mostly take turns) kept 0.6 of a core busy on average, measured
#: with ``/usr/bin/time`` over a 20 s t2s episode; rounded up so that a node runs no more
#: episodes at a time than it has cores.
DEFAULT_CPUS_PER_EPISODE = 1.0

RUN_EXPERIMENT_DOC = """Reproduce the paper's tables through the three-node stack (lockstep), every episode recorded.

    python scripts/run_experiment.py --table all --jobs 2            # both protocols, seeds 42-51
    python scripts/run_experiment.py --table 1 --protocol scaled --seeds 42-44
    python scripts/run_experiment.py --table all --backend ray --address auto   # on a Ray cluster
    python scripts/run_experiment.py --plant quad3d --table wind --jobs 2      # the 3D wind table
    python scripts/run_experiment.py --plant quad3d --table wind_none wind_realtime
    python scripts/run_experiment.py --table methods --jobs 2                 # its planar part
    python scripts/run_experiment.py --plant quad3d --table methods --jobs 2  # its 3D parts

Tables (``--table``, several allowed; ``all``: every table of ``--plant``): planar 1, 2, 3,
payload (the paper's, both protocols); quad3d wind ({hover, circle, figure8} x {mwi, tii,
combined}), wind_none (the same tasks without wind) and wind_realtime (circle under combined in
realtime mode, the 20 ms deadline enforced, the learner on its own CPU; its groups run one at a
time after the lockstep ones, whatever ``--jobs`` says). Without ``--seeds`` each table runs its
own default seeds (42-51; wind_realtime 42-44).

``methods`` (not part of ``all``): every method the plant can fly, its parts of ``--plant`` -
planar methods_planar (Table 1's conditions, scaled); quad3d methods_quad3d ({circle, figure8} x
{none, mwi, combined, strong}) and methods_realtime (circle under combined, realtime, seeds
42-44). Besides each part's files it writes ``<out>/methods.md``: every part with results, the
realtime pass beside the same seeds' lockstep cells, and the per-method cost from the benchmark
files in ``<out>/bench`` (t2s_tools/experiments/methods_table.py).

The learned methods of Tables 1-3 and of the 3D tables also run alone, with the controller's
nominal fallback disabled (``controller.fallback_enabled=false``), as rows ``<method> (alone)``
beside those behind the safety net: twice the learned episodes. ``--fallback on`` runs (or checks)
only the episodes behind the net, ``--fallback off`` only those alone.

The episodes that differ only in their seed form a group; each group runs through one
``scripts/run_stack.py --seeds ...`` call on its own private ROS domain (``--jobs N``: N groups at
a time; ``--backend ray``: one Ray task per group, see docs/cluster.md). Every episode is recorded
to ``<out>/logs/<key>.mcap``, its ē recomputed from the log and stored in
``<out>/episodes/<key>.json``. A rerun skips finished episodes (``--force`` redoes them). A lost
episode is retried once on its own and otherwise reported and shown as incomplete in its cell -
never dropped from a mean. Writes ``<out>/table{1,2,3,payload}.json`` / ``<out>/quad3d_<table>.json``
and ``.md`` and the figures.
"""


def add_backend_args(ap: argparse.ArgumentParser) -> None:
    """The options that choose where episodes run (shared by run_experiment.py and sweep.py)."""
    ap.add_argument('--backend', default='local', choices=('local', 'ray'),
                    help='local: --jobs groups at a time here; ray: one Ray task per group')
    ap.add_argument('--jobs', type=int, default=1, help='local: groups run at a time')
    ap.add_argument('--address', default=None,
                    help="ray: the cluster to join ('auto' or HOST:PORT of the head); "
                         'default: start a Ray instance on this machine')
    ap.add_argument('--cpus-per-episode', type=float, default=DEFAULT_CPUS_PER_EPISODE,
                    help='ray: CPUs each task asks for (default %(default)s, measured)')
    ap.add_argument('--logs', default='return', choices=('return', 'shared'),
                    help='ray: return the logs to the driver as bytes (default), or write them '
                         'straight into --out, which must then be a path every node shares')
    ap.add_argument('--max-group', type=int, default=0,
                    help='at most this many seeds per run_stack call / Ray task (0: all)')
    ap.add_argument('--force', action='store_true', help='rerun episodes that already have results')
    ap.add_argument('--timeout', type=float, default=300.0, help='per-episode limit (wall s)')
    ap.add_argument('--duration', type=float, default=20.0,
                    help='episode length (s); the tables are defined for 20 s')
    ap.add_argument('--plant', default='planar', choices=PLANTS,
                    help='the vehicle (passed to run_stack.py); run_experiment.py runs its tables')


def backend_from_args(args: argparse.Namespace) -> Backend:
    """The :class:`Backend` the options ask for."""
    return Backend(args.backend, jobs=args.jobs, address=args.address,
                   cpus_per_episode=args.cpus_per_episode, logs=args.logs, max_group=args.max_group)


def settings_from_args(args: argparse.Namespace, variants: dict[str, str] | None = None) -> RunSettings:
    """The :class:`RunSettings` the options ask for (the driver's numeric environment included)."""
    return RunSettings(timeout_s=args.timeout, duration_s=args.duration, env=driver_env(),
                       variants=variants or {}, plant=getattr(args, 'plant', 'planar'))


def print_failures(progress: Progress) -> None:
    """The failed episodes and the totals, on stderr."""
    for res in progress.failed:
        print(f'FAILED {res["key"]}: {res.get("error", "")[-300:]}', file=sys.stderr)
    print(f'total wall {progress.elapsed_s / 60:.1f} min, {len(progress.failed)} failed',
          file=sys.stderr)


def check_stored(specs: list[EpisodeSpec], out: Path, settings: RunSettings) -> int:
    """``--check``: one line per stale or missing episode and a count (those of the methods alone,
    :attr:`EpisodeSpec.fallback` False, also on their own); 1 if any, else 0.
    """
    counts = {'current': 0, 'stale': 0, 'missing': 0}
    alone = dict.fromkeys(counts, 0)
    for spec in {s.key: s for s in specs}.values():
        path = paths(out, spec)[1]
        try:
            stored = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            state, why = 'missing', ''
        else:
            why = provenance.stale_reason(stored, settings.provenance(spec))
            state = 'stale' if why else 'current'
        counts[state] += 1
        alone[state] += not spec.fallback
        if state != 'current':
            print(f'{state:<8} {spec.key}' + (f': {why}' if why else ''))
    print(f'{counts["current"]} current, {counts["stale"]} stale, {counts["missing"]} missing '
          f'(alone: {alone["current"]} current, {alone["stale"]} stale, {alone["missing"]} '
          f'missing; source {provenance.source_hash()}, commit {provenance.commit()})')
    return 1 if counts['stale'] or counts['missing'] else 0


def run_experiment_main(argv: list[str] | None = None) -> int:
    """scripts/run_experiment.py."""
    ap = argparse.ArgumentParser(description=RUN_EXPERIMENT_DOC,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--table', nargs='+', default=['all'], choices=(*TABLE_DEFS, *TABLE_GROUPS, 'all'))
    ap.add_argument('--protocol', default='both', choices=('scaled', 'paper', 'both'),
                    help='the planar tables\' protocols (the 3D tables have one)')
    ap.add_argument('--seeds', default=None, help='e.g. 42-51 or 42,43 (default: each table\'s own)')
    ap.add_argument('--out', default='results')
    ap.add_argument('--no-figures', action='store_true')
    ap.add_argument('--methods', nargs='+', default=None,
                    help='run only these methods of the tables (the other cells show incomplete)')
    ap.add_argument('--conditions', nargs='+', default=None, metavar='TASK/DISTURBANCE',
                    help='run only these columns of the tables, e.g. circle/combined')
    ap.add_argument('--fallback', default='both', choices=('both', 'on', 'off'),
                    help='which episodes to run: both (default), on (behind the nominal fallback, '
                         'the bounds included) or off (the learned methods alone); the rows not '
                         'run show incomplete')
    ap.add_argument('--check', action='store_true',
                    help='run nothing: list the stored episodes of the tables that are stale (made '
                         'by other source or configuration) or missing; exit status 1 if any')
    add_backend_args(ap)
    args = ap.parse_args(argv)

    tables = tuple(dict.fromkeys(t for name in args.table for t in tables_of(name, args.plant)))
    if not tables:
        ap.error(f'--table {" ".join(args.table)}: no table of plant {args.plant}')
    wrong = [t for t in tables if TABLE_DEFS[t].plant != args.plant]
    if wrong:
        ap.error(f'--table {" ".join(wrong)}: not a table of plant {args.plant} '
                 f'(its tables: {", ".join(PLANT_TABLES[args.plant])}; --plant chooses the plant)')
    protocols = ('scaled', 'paper') if args.protocol == 'both' else (args.protocol,)
    seeds_of: dict[str, list[int]] = {}
    for table in tables:
        text = args.seeds if args.seeds is not None else TABLE_DEFS[table].seeds
        try:
            seeds_of[table] = parse_seeds(text)
        except ValueError:
            ap.error(f'--seeds {text!r}: expected e.g. 42-51 or 42,43,47')
    out = Path(args.out)
    todo = [spec for t in tables for spec in episodes([t], protocols, seeds_of[t])
            if (args.methods is None or spec.method in args.methods) and
            (args.conditions is None or
             f'{spec.condition.task}/{spec.condition.disturbance}' in args.conditions) and
            (args.fallback == 'both' or spec.fallback == (args.fallback == 'on'))]
    if not todo:
        ap.error('no episode left: --methods / --conditions / --fallback match none of the '
                 'tables\' cells')
    unique = {spec.key for spec in todo}  # a condition shared by two tables runs once
    if args.check:
        return check_stored(todo, out, settings_from_args(args))
    backend = backend_from_args(args)
    where = f'{args.jobs} job(s)' if backend.name == 'local' else f'Ray at {args.address or "a new local instance"}'
    print(f'{len(unique)} episodes ({len(todo)} table entries), {where}, out {out}',
          file=sys.stderr, flush=True)
    settings = settings_from_args(args)
    progress = Progress(len(unique))
    lockstep = [s for s in todo if s.mode == 'lockstep']
    timed = [s for s in todo if s.mode != 'lockstep']
    if lockstep:
        run_specs(lockstep, out, settings, backend, force=args.force, progress=progress)
    if timed:   # realtime episodes one group at a time: nothing else competes for the CPUs
        alone = Backend(backend.name, jobs=1, address=backend.address,
                        cpus_per_episode=max(backend.cpus_per_episode, 2.0), logs=backend.logs,
                        max_group=backend.max_group)
        run_specs(timed, out, settings, alone, force=args.force, progress=progress)
    for table in tables:
        tdef = TABLE_DEFS[table]
        seeds = seeds_of[table]
        # The whole table: this run's episodes and those stored by earlier runs (--methods and
        # --conditions choose what runs, not what the table shows).
        results = dict(progress.results)
        for spec in episodes([table], protocols, seeds):
            if spec.key not in results:
                stored = stored_result(out, spec, settings)
                if stored is not None:
                    results[spec.key] = stored
        cells = [c for p in tdef.protocols_for(protocols)
                 for c in aggregate(table, p, results, seeds)]
        (out / f'{tdef.stem}.json').write_text(json.dumps(
            {'table': table, 'plant': tdef.plant, 'mode': tdef.mode, 'seeds': seeds,
             'duration_s': args.duration, 'ddof': tdef.ddof,
             'cells': [c.to_dict() for c in cells]}, indent=1))
        (out / f'{tdef.stem}.md').write_text(markdown_table(table, cells))
        print(markdown_table(table, cells))
    if set(tables) & set(METHODS_PARTS):   # the group's document, from every part with results
        print(f'methods table: {write_methods_document(out)}')
    if not args.no_figures:
        paper = [t for t in tables if t in TABLES]
        if paper:   # the paper's figures
            for path in make_figures(out, progress.results, seeds_of[paper[0]]):
                print(f'figure: {path}')
        for table in tables:
            for path in make_table_figures(out, table, seeds_of[table]):
                print(f'figure: {path}')
    print_failures(progress)
    return 1 if progress.failed else 0
