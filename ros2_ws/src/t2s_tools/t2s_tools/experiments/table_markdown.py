"""A table's cells (:func:`t2s_tools.experiments.tables.aggregate`) as Markdown (ROS-free).

One row per method and one column per (protocol, condition); a method reported alone
(:attr:`~t2s_tools.experiments.tables.TableDef.alone`) has its row ``<method> (alone)`` right
below the row behind the safety net, both with their fallback figures.
"""
from __future__ import annotations

import math
from typing import Callable

from t2s_tools.experiments.tables import TABLE_DEFS, Cell


def _pm(mean: float | None, std: float | None, digits: int = 4) -> str:
    if std is None or not math.isfinite(std):
        return f'{mean:.{digits}f} ± n/a'
    return f'{mean:.{digits}f} ± {std:.{digits}f}'


def markdown_table(table: str, cells: list[Cell], mode: str | None = None) -> str:
    """Markdown: one row per method (and per method alone), one column per (protocol,
    condition); ours ± std | paper. Tables whose :attr:`TableDef.columns` ask for them get an
    attitude, a deadline-miss and a crash table too. ``mode``: what the heading says the episodes
    ran in (default: the table's mode).
    """
    tdef = TABLE_DEFS.get(table)
    cols = []
    for c in cells:
        if (c.protocol, c.condition) not in cols:
            cols.append((c.protocol, c.condition))
    rows: dict[tuple[str, bool], str] = {}
    for c in cells:
        rows.setdefault((c.method, c.fallback), c.row)
    by = {(c.protocol, c.condition, c.method, c.fallback): c for c in cells}
    head = '| method | ' + ' | '.join(f'{p}: {cond}' if p else cond for p, cond in cols) + ' |'

    def section(fmt: Callable[[Cell], str]) -> list[str]:
        lines = [head, '|' + '---|' * (len(cols) + 1)]
        for (m, on), label in rows.items():
            row = [label]
            for p, cond in cols:
                c = by.get((p, cond, m, on))
                row.append('' if c is None else fmt(c))
            lines.append('| ' + ' | '.join(row) + ' |')
        return lines

    def position(c: Cell) -> str:
        ours = (_pm(c.mean, c.std) if math.isfinite(c.mean)
                else f'incomplete (missing seeds {c.missing_seeds})')
        if c.captured_share is not None and c.method not in ('nominal', 'oracle'):
            ours += f' ({100 * c.captured_share:.0f} %)'
        if c.crashed_seeds:
            ours += f' [{len(c.crashed_seeds)} crashed: seeds {c.crashed_seeds}]'
        if c.fallback_steps_total:
            behind = sum(1 for f in c.fallback_steps if f > 0)
            ours += f' [fallback: {c.fallback_steps_total} steps in {behind} episode(s)]'
        if not c.fallback and c.degradations_total:
            hit = sum(1 for d in c.degradations if d > 0)
            ours += f' [degraded {c.degradations_total} times in {hit} episode(s)]'
        if c.paper_mean is not None:
            paper = f'{c.paper_mean:.4f}' + (f' ± {c.paper_std:.4f}' if c.paper_std else '')
            ours += f' / paper {paper}'
        return ours

    def attitude(c: Cell) -> str:
        return _pm(c.attitude_mean, c.attitude_std) if c.attitude_mean is not None else 'incomplete'

    def thrust(c: Cell) -> str:
        return f'{c.thrust_rate_mean:.3f}' if c.thrust_rate_mean is not None else 'not recorded'

    def fallback(c: Cell) -> str:
        if c.fallback_steps_total is None:
            return 'not recorded'
        if not c.fallback:   # 0 by construction: how often the net would have caught it
            degraded = ('not recorded' if c.degradations_total is None
                        else f'{c.degradations_total} degradation(s)')
            return f'{c.fallback_steps_total} (disabled; {degraded})'
        return f'{c.fallback_steps_total} (max {max(c.fallback_steps)} / episode)'

    def misses(c: Cell) -> str:
        if c.misses_total is None:
            return 'incomplete'
        return f'{c.misses_total} (max {max(c.deadline_misses)} / episode)'

    def crashes(c: Cell) -> str:
        crashed = c.crashed_seeds
        return f'{len(crashed)} of {len(c.seeds)}' + (f' (seeds {crashed})' if crashed else '')

    columns = tdef.columns if tdef else ('position',)
    title = tdef.title if tdef else f'Table {table}'
    if columns == ('position',):   # the paper's tables, as published
        note = ('\nCells: our ē mean ± std over seeds (share of the attainable gain, nominal→oracle, '
                'captured; only where the oracle gains > 2 % over nominal) / the paper\'s value. '
                'The paper reports its values at the paper protocol\'s magnitudes; they are shown '
                'beside both protocols for reference. [fallback: N steps] marks a cell whose '
                'episodes flew N control steps on the nominal model (the safety fallback). A row '
                '"(alone)" is the method with the fallback disabled; [degraded N times] counts the '
                'degradations it flew through.\n')
        return f'### {title}\n\n' + '\n'.join(section(position)) + '\n' + note
    seeds = sorted({s for c in cells for s in c.seeds + c.missing_seeds})
    ddof = cells[0].ddof if cells else tdef.ddof
    mode = mode or (tdef.mode if tdef else 'lockstep')
    parts = [f'### {title}\n', f'Seeds {seeds}, {mode}; mean ± std over seeds (ddof {ddof}).\n',
             '**Position error ē (m)**, time mean over the episode from the ground truth (share of '
             'the nominal→oracle gain captured, where the oracle gains > 2 % over nominal):\n',
             '\n'.join(section(position)) + '\n']
    if 'attitude' in columns:
        parts += ['**Attitude error (rad)**, time-mean SO(3) geodesic angle to the reference '
                  'attitude:\n', '\n'.join(section(attitude)) + '\n',
                  # the 3D tables: how much the commands chatter
                  '**Command chatter** (`thrust_rate_rms`), RMS step-to-step change of the applied '
                  'thrusts over hover thrust, mean over seeds:\n', '\n'.join(section(thrust)) + '\n']
    parts += ['**Fallback steps**, control steps flown on the nominal model by the safety '
              'fallback (the residual off), summed over seeds; a row alone has the fallback '
              'disabled and shows the degradations it flew through instead:\n',
              '\n'.join(section(fallback)) + '\n']
    if 'misses' in columns:
        parts += ['**Deadline misses**, steps taken without the command that answered their '
                  'state, summed over seeds:\n', '\n'.join(section(misses)) + '\n']
    if 'crashes' in columns:
        parts += ['**Crashes**, episodes of the seeds run that ended in a crash (their figures '
                  'count up to the crash):\n', '\n'.join(section(crashes)) + '\n']
    return '\n'.join(parts)
