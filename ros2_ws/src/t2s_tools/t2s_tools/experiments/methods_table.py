"""The methods table: every method on both vehicles as one Markdown document (ROS-free, reads the
tables' and the benchmarks' JSON files only).

Its parts are tables of their own (:data:`~t2s_tools.experiments.tables.TABLE_GROUPS`
``methods``), run and aggregated by the one runner, their claims checked by
:func:`~t2s_tools.experiments.claims.methods_claims`: ``methods_planar``, ``methods_quad3d`` and
``methods_realtime``. ``<out>/methods.md`` (:func:`methods_document`) holds the two lockstep
parts' tables, the realtime pass beside the same seeds' lockstep cells (aggregated from the
lockstep part's cells, :func:`lockstep_beside`: no episode runs twice) and the cost of each method
from the benchmarks' JSON lines (:func:`cost_markdown`), each where it exists:

* ``<out>/bench/<plant>_<method>_mpc.json``: ``scripts/bench_mpc.py --plant P --method M --json``,
  the MPC step (``Controller.solve``, wall time per step, median and p99) of the learned method
  ``M``; nominal's is the nominal loop of any such file, copied to ``<plant>_nominal_mpc.json``.
* ``<out>/bench/<plant>_<method>_update.json``: ``scripts/bench_update.py --plant P --method M
  --json``, the fast and slow updates' compute time, median (a learned method only).
* ``<out>/bench/<plant>_<method>_realtime.json``: ``scripts/bench_realtime.py --plant P --method M
  --json``, the peak resident memory of each node.

A file holds a benchmark's whole output or its last line; "not measured" where it is absent.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Iterable

from t2s_common.core.methods import LEARNED_METHODS
from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import TABLE_DEFS, TABLE_GROUPS, Cell, aggregate, table_def

PARTS = TABLE_GROUPS['methods']
PLANAR, LOCKSTEP, REALTIME = PARTS
"""The planar part, the 3D lockstep part and the 3D realtime pass."""
DOCUMENT = 'methods.md'
BENCH_DIR = 'bench'
#: The benchmark behind each kind of cost file (``<plant>_<method>_<kind>.json``).
BENCHES = {'mpc': 'scripts/bench_mpc.py', 'update': 'scripts/bench_update.py',
           'realtime': 'scripts/bench_realtime.py'}
NOT_MEASURED = 'not measured'


def cell_results(table: str, cells: Iterable[Cell]) -> dict[str, dict]:
    """The per-episode results ``{EpisodeSpec.key: result}`` of ``table`` as its ``cells`` hold
    them, seed by seed (ē, attitude error, thrust rate, misses, fallback steps, degradations,
    crash): what :func:`~t2s_tools.experiments.tables.aggregate` takes, e.g. over fewer seeds.
    """
    tdef = table_def(table)
    out = {}
    for c in cells:
        cond = next(k for k in tdef.conditions(c.protocol) if k.label == c.condition)
        for i, seed in enumerate(c.seeds):
            def at(values: list) -> float | int | None:
                return values[i] if values else None   # (empty: not recorded for every seed)

            out[tdef.spec(c.protocol, c.method, cond, seed, c.fallback).key] = {
                'ok': True, 'mean_error': c.errors[i],
                'mean_attitude_error_rad': at(c.attitude_errors),
                'thrust_rate_rms': at(c.thrust_rates), 'deadline_misses': at(c.deadline_misses),
                'fallback_steps': at(c.fallback_steps), 'degradations': at(c.degradations),
                'crashed': seed in c.crashed_seeds}
    return out


def lockstep_beside(lockstep: Iterable[Cell], seeds: list[int]) -> list[Cell]:
    """The lockstep part's cells of the realtime pass's conditions over the pass's ``seeds``
    (their captured share against nominal and the oracle over the same seeds), from the lockstep
    part's ``cells``: the same episodes, a seed missing there is missing here.
    """
    labels = {c.label for c in table_def(REALTIME).conditions('')}
    return [c for c in aggregate(LOCKSTEP, '', cell_results(LOCKSTEP, lockstep), seeds)
            if c.condition in labels]


def realtime_markdown(realtime: list[Cell], beside: list[Cell]) -> str:
    """The realtime pass, one column per condition in realtime and one in lockstep beside it."""
    cells = ([replace(c, condition=f'{c.condition}, realtime') for c in realtime]
             + [replace(c, condition=f'{c.condition}, lockstep') for c in beside])
    return markdown_table(REALTIME, cells, mode='realtime beside lockstep')


def read_bench(path: Path) -> dict | None:
    """The JSON line of a benchmark's output stored in ``path`` (its last line that is a JSON
    object); None if there is no such file; ValueError if it holds no JSON line.
    """
    if not path.exists():
        return None
    for line in reversed(path.read_text().splitlines()):
        if line.strip().startswith('{'):
            return json.loads(line)
    raise ValueError(f'{path}: no JSON line (run the benchmark with --json)')


def bench_path(out: Path, plant: str, method: str, kind: str) -> Path:
    """Where the ``kind`` (:data:`BENCHES`) cost file of ``method`` on ``plant`` goes."""
    return out / BENCH_DIR / f'{plant}_{method}_{kind}.json'


def _ms(stats: dict) -> str:
    return f'{stats["median_ms"]:.2f} ms'


def _mpc_cost(doc: dict, plant: str, method: str) -> str:
    if doc.get('plant', plant) != plant:
        return f'wrong file (plant {doc.get("plant")})'
    if method != 'nominal' and doc.get('method') != method:
        return f'wrong file (method {doc.get("method")})'
    stats = doc['nominal' if method == 'nominal' else 'residual']
    return f'{_ms(stats)} (p99 {stats["p99_ms"]:.2f})'


def _update_cost(doc: dict, plant: str, method: str) -> str:
    if doc.get('plant', plant) != plant or doc.get('method') != method:
        return f'wrong file ({doc.get("plant")}, {doc.get("method")})'
    return ', '.join(f'{name} {_ms(doc[name])}' if doc.get(name) else f'no {name} update'
                     for name in ('fast', 'slow'))


def _memory(doc: dict, plant: str, method: str) -> str:
    if doc.get('method') != method:
        return f'wrong file (method {doc.get("method")})'
    peak = doc.get('peak_rss_mb') or {}
    return ', '.join(f'{node} {mb:.0f} MB' for node, mb in sorted(peak.items())) or 'not given'


def cost_markdown(out: Path) -> str:
    """The cost block: one row per (plant, method) of the lockstep parts, from the cost files under
    ``<out>/bench`` (:func:`bench_path`); "not measured" where a file is absent.
    """
    lines = ['| plant | method | MPC step, median (p99) | update, median | peak memory |',
             '|---|---|---|---|---|']
    for part in (PLANAR, LOCKSTEP):
        tdef = TABLE_DEFS[part]
        for method in tdef.methods:
            row = [tdef.plant, method]
            for kind, render in (('mpc', _mpc_cost), ('update', _update_cost),
                                 ('realtime', _memory)):
                if kind == 'update' and method not in LEARNED_METHODS:
                    row.append('no learner')
                    continue
                path = bench_path(out, tdef.plant, method, kind)
                try:
                    doc = read_bench(path)
                except (ValueError, OSError) as exc:
                    row.append(f'unreadable ({exc})')
                    continue
                row.append(NOT_MEASURED if doc is None else render(doc, tdef.plant, method))
            lines.append('| ' + ' | '.join(row) + ' |')
    return ('### Cost per method\n\nFrom the benchmarks\' JSON lines in '
            f'`{out / BENCH_DIR}/<plant>_<method>_{{mpc,update,realtime}}.json` '
            '(`bench_mpc.py`: `Controller.solve` per closed-loop step, wall time; `bench_update.py`: '
            'compute time of each fast and slow update; `bench_realtime.py`: peak resident memory '
            'of each node):\n\n' + '\n'.join(lines) + '\n')


def _cells(out: Path, table: str) -> tuple[list[Cell], list[int]] | None:
    """The cells and seeds of ``table`` stored in ``out`` (None: no results file)."""
    path = out / f'{TABLE_DEFS[table].stem}.json'
    if not path.exists():
        return None
    doc = json.loads(path.read_text())
    return [Cell(**c) for c in doc['cells']], list(doc['seeds'])


def methods_document(out: Path) -> str:
    """``methods.md``: every part with results in ``out``, the realtime pass beside lockstep, and
    the cost block.
    """
    parts = ['## The methods table\n',
             'Every method each vehicle can fly, behind the safety net and (the learned ones) '
             'alone; built from the results in `' + str(out) + '`.\n']
    for name in PARTS:
        tdef = TABLE_DEFS[name]
        found = _cells(out, name)
        if found is None:
            parts.append(f'### {tdef.title}\n\nNo results (`{tdef.stem}.json`): '
                         f'`python scripts/run_experiment.py --plant {tdef.plant} --table methods`.\n')
        elif name == REALTIME:
            cells, seeds = found
            lockstep = _cells(out, LOCKSTEP)
            parts.append(realtime_markdown(cells, lockstep_beside(lockstep[0] if lockstep else [],
                                                                  seeds)))
        else:
            parts.append(markdown_table(name, found[0]))
    parts.append(cost_markdown(out))
    return '\n'.join(parts)


def write_document(out: Path) -> Path:
    """Write :func:`methods_document` to ``<out>/methods.md``; returns its path."""
    path = out / DOCUMENT
    path.write_text(methods_document(out))
    return path
