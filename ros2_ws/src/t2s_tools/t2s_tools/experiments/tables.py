"""The paper's experiments as data: which episodes each table needs, the paper's numbers, and the
aggregation of per-episode results into tables (ROS-free; :mod:`t2s_tools.experiments.runner` runs
them).

Tables:

* Table 1 - all methods, stabilization, linear and periodic.
* Table 2 - nominal, neural, t2s on circle and figure8, linear and periodic.
* Table 3 - nominal, neural, t2s on stabilization, periodic (A, T) sweep, polynomial, linear_step.
* payload (beyond the paper, scaled protocol only) - all methods, stabilization and circle.

The oracle runs in every cell as the attainable bound; the captured share of the attainable gain is
(ē_nominal − ē_method) / (ē_nominal − ē_oracle).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np

LEARNED_AND_NOMINAL = ('nominal', 'neural', 't2s_no_time', 't2s_one_scale', 't2s')
TABLE_METHODS = {
    '1': LEARNED_AND_NOMINAL + ('oracle',),
    '2': ('nominal', 'neural', 't2s', 'oracle'),
    '3': ('nominal', 'neural', 't2s', 'oracle'),
    'payload': LEARNED_AND_NOMINAL + ('oracle',),
}
TABLES = ('1', '2', '3', 'payload')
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

    @property
    def key(self) -> str:
        """File-name-safe unique id."""
        return self.key_template.format(seed=self.seed)

    @property
    def key_template(self) -> str:
        """:attr:`key` with ``{seed}`` for the seed: the same for every seed of a group."""
        c = self.condition
        extra = '' if c.amplitude is None else f'-A{c.amplitude:g}-T{c.period_s:g}'
        variant = f'{self.variant}-' if self.variant else ''
        return f'{variant}{self.protocol}-{c.task}-{c.disturbance}{extra}-{self.method}-s{{seed}}'

    @property
    def group(self) -> tuple:
        """Everything but the seed: episodes with the same group can share one set of node
        processes (``run_stack.py --seeds``).
        """
        return (self.variant, self.protocol, self.method, self.condition)

    def run_stack_args(self) -> list[str]:
        """Arguments of scripts/run_stack.py for this episode."""
        c = self.condition
        args = ['--method', self.method, '--task', c.task, '--disturbance', c.disturbance,
                '--protocol', self.protocol, '--seed', str(self.seed)]
        if c.amplitude is not None:
            args += ['--A', repr(c.amplitude), '--period', repr(c.period_s)]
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


def conditions(table: str, protocol: str) -> list[Condition]:
    """Columns of ``table`` under ``protocol`` (payload exists only under scaled)."""
    if table == '1':
        return [Condition('stabilization', 'linear'), Condition('stabilization', 'periodic')]
    if table == '2':
        return [Condition(task, d) for d in ('linear', 'periodic') for task in ('circle', 'figure8')]
    if table == '3':
        scale = PROTOCOL_SCALE[protocol]
        out = [Condition('stabilization', 'periodic', round(a * scale, 10), t)
               for a, t in TABLE3_PERIODIC]
        return out + [Condition('stabilization', 'polynomial'), Condition('stabilization', 'linear_step')]
    if table == 'payload':
        return [] if protocol != 'scaled' else [Condition('stabilization', 'payload'),
                                                Condition('circle', 'payload')]
    raise ValueError(f'unknown table {table!r}; expected one of {TABLES}')


def episodes(tables: Iterable[str], protocols: Iterable[str], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """Every episode the tables need (a condition shared by two tables runs once per table)."""
    out = []
    seeds = list(seeds)
    for table in tables:
        for protocol in protocols:
            for cond in conditions(table, protocol):
                for method in TABLE_METHODS[table]:
                    for seed in seeds:
                        out.append(EpisodeSpec(table, protocol, method, cond, seed))
    return out


# The paper's values, keyed by (table, condition label under the paper protocol, method).
_P1 = {'nominal': (0.0261, 0.0376), 'neural': (0.0221, 0.0339), 't2s_no_time': (0.0161, 0.0324),
       't2s_one_scale': (0.0229, 0.0274), 't2s': (0.0151, 0.0228)}
_P1_STD = {'nominal': (0.0058, 0.0056), 'neural': (0.0069, 0.0077), 't2s_no_time': (0.0059, 0.0010),
           't2s_one_scale': (0.0078, 0.0082), 't2s': (0.0059, 0.0066)}
_P2 = {  # (linear circle, linear figure8, periodic circle, periodic figure8)
    'nominal': (0.0264, 0.0263, 0.0408, 0.0377), 'neural': (0.0261, 0.0228, 0.0404, 0.0358),
    't2s': (0.0216, 0.0199, 0.0348, 0.0280)}
_P3 = {  # 6 periodic (A, T), polynomial, linear_step
    'nominal': (0.0194, 0.0201, 0.0376, 0.0395, 0.0562, 0.0620, 0.0294, 0.0375),
    'neural': (0.0209, 0.0210, 0.0339, 0.0405, 0.0418, 0.0653, 0.0231, 0.0266),
    't2s': (0.0163, 0.0191, 0.0228, 0.0322, 0.0297, 0.0453, 0.0179, 0.0204)}


def paper_value(table: str, column: int, method: str) -> tuple[float, float | None] | None:
    """The paper's (mean, std or None) for column index ``column`` of ``table``, if it has one."""
    if table == '1' and method in _P1:
        return _P1[method][column], _P1_STD[method][column]
    if table == '2' and method in _P2:
        return _P2[method][column], None
    if table == '3' and method in _P3:
        return _P3[method][column], None
    return None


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

    def to_dict(self) -> dict:
        return asdict(self)


def aggregate(table: str, protocol: str, results: dict[str, dict], seeds: list[int]) -> list[Cell]:
    """Cells of ``table`` under ``protocol`` from per-episode results {EpisodeSpec.key: result}.

    A cell with a missing or failed seed keeps ``mean = nan`` and lists the missing seeds: a failed
    episode is never silently dropped from a mean.
    """
    cells = []
    for col, cond in enumerate(conditions(table, protocol)):
        means = {}
        for method in TABLE_METHODS[table]:
            errs, have, missing = [], [], []
            for seed in seeds:
                res = results.get(EpisodeSpec(table, protocol, method, cond, seed).key)
                if res is None or not math.isfinite(res.get('mean_error', math.nan)):
                    missing.append(seed)
                else:
                    errs.append(float(res['mean_error']))
                    have.append(seed)
            mean = float(np.mean(errs)) if errs and not missing else math.nan
            std = float(np.std(errs)) if errs and not missing else math.nan
            means[method] = mean
            paper = paper_value(table, col, method)
            cells.append(Cell(protocol, cond.label, method, errs, have, missing, mean, std,
                              paper[0] if paper else None, paper[1] if paper else None, None))
        nom, orc = means.get('nominal', math.nan), means.get('oracle', math.nan)
        gain = nom - orc
        for cell in cells[-len(TABLE_METHODS[table]):]:
            # A share of a gain within seed noise says nothing: only where the oracle gains > 2 %.
            if math.isfinite(cell.mean) and math.isfinite(gain) and gain > MIN_GAIN_FRACTION * nom:
                cell.captured_share = (nom - cell.mean) / gain
    return cells


def markdown_table(table: str, cells: list[Cell]) -> str:
    """Markdown: one row per method, one column per (protocol, condition); ours ± std | paper."""
    cols = []
    for c in cells:
        if (c.protocol, c.condition) not in cols:
            cols.append((c.protocol, c.condition))
    methods = []
    for c in cells:
        if c.method not in methods:
            methods.append(c.method)
    by = {(c.protocol, c.condition, c.method): c for c in cells}
    head = '| method | ' + ' | '.join(f'{p}: {cond}' for p, cond in cols) + ' |'
    lines = [head, '|' + '---|' * (len(cols) + 1)]
    for m in methods:
        row = [m]
        for p, cond in cols:
            c = by.get((p, cond, m))
            if c is None:
                row.append('')
                continue
            ours = (f'{c.mean:.4f} ± {c.std:.4f}' if math.isfinite(c.mean)
                    else f'incomplete (missing seeds {c.missing_seeds})')
            if c.captured_share is not None and m not in ('nominal', 'oracle'):
                ours += f' ({100 * c.captured_share:.0f} %)'
            if c.paper_mean is not None:
                paper = f'{c.paper_mean:.4f}' + (f' ± {c.paper_std:.4f}' if c.paper_std else '')
                ours += f' / paper {paper}'
            row.append(ours)
        lines.append('| ' + ' | '.join(row) + ' |')
    note = ('\nCells: our ē mean ± std over seeds (share of the attainable gain, nominal→oracle, '
            'captured; only where the oracle gains > 2 % over nominal) / the paper\'s value. '
            'The paper reports its values at the paper protocol\'s magnitudes; they are shown '
            'beside both protocols for reference.\n')
    return f'### Table {table}\n\n' + '\n'.join(lines) + '\n' + note



# ----------------------------------------------------------------------------------------------
# The paper's claims, checked on the aggregated cells
# ----------------------------------------------------------------------------------------------
#: Paper protocol: a learned method may be at most this much worse than nominal in any cell.
MAX_HARM_FRACTION = 0.05
#: Scaled protocol, Table 1: the share of the attainable gain t2s must capture.
MIN_T2S_SHARE = 0.5


@dataclass
class Claim:
    """One checked statement: which claim, where, whether it holds, and the numbers behind it."""

    claim: str
    table: str
    protocol: str
    condition: str
    holds: bool | None
    """None: not decidable (a cell is incomplete or missing)."""
    detail: str

    def to_dict(self) -> dict:
        return asdict(self)


def _means(cells: Iterable[Cell]) -> dict[tuple[str, str], dict[str, float]]:
    out: dict[tuple[str, str], dict[str, float]] = {}
    for c in cells:
        out.setdefault((c.protocol, c.condition), {})[c.method] = c.mean
    return out


def check_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The issue-5 claims for one table's cells (both protocols, whatever is present).

    Scaled, Table 1: t2s lowest of the five learned-or-nominal methods; t2s_no_time and
    t2s_one_scale better than nominal; t2s captures >= MIN_T2S_SHARE of the nominal->oracle gain.
    Scaled, Tables 2, 3, payload: t2s beats nominal and neural (captured share reported).
    Paper protocol, every table: no learned method more than MAX_HARM_FRACTION worse than nominal;
    the oracle's gain over nominal is reported.
    """
    out = []
    for (protocol, cond), m in _means(cells).items():
        def claim(name: str, holds: bool | None, detail: str) -> None:
            out.append(Claim(name, table, protocol, cond, holds, detail))

        def have(*names: str) -> bool:
            return all(math.isfinite(m.get(n, math.nan)) for n in names)

        nom, orc, t2s = m.get('nominal', math.nan), m.get('oracle', math.nan), m.get('t2s', math.nan)
        share = (nom - t2s) / (nom - orc) if math.isfinite(nom - orc) and nom != orc else math.nan
        gain_txt = (f'oracle gains {100 * (nom - orc) / nom:.1f} % over nominal'
                    if math.isfinite(nom - orc) else 'oracle incomplete')
        if protocol == 'scaled':
            if table == '1':
                rivals = {k: v for k, v in m.items() if k in LEARNED_AND_NOMINAL and k != 't2s'}
                best_rival = min(rivals, key=rivals.get) if rivals else None
                claim('t2s lowest of the five',
                      t2s < min(rivals.values()) if have('t2s', *rivals) and rivals else None,
                      f't2s {t2s:.5f}, best other {best_rival} {rivals.get(best_rival, math.nan):.5f}')
                for name in ('t2s_no_time', 't2s_one_scale'):
                    v = m.get(name, math.nan)
                    claim(f'{name} better than nominal', v < nom if have(name, 'nominal') else None,
                          f'{name} {v:.5f}, nominal {nom:.5f}')
                claim(f't2s captures >= {MIN_T2S_SHARE:.0%} of the gain',
                      share >= MIN_T2S_SHARE if have('nominal', 'oracle', 't2s') else None,
                      f'share {share:.2f} ({gain_txt})')
            else:
                neural = m.get('neural', math.nan)
                claim('t2s beats nominal and neural',
                      t2s < min(nom, neural) if have('t2s', 'nominal', 'neural') else None,
                      f't2s {t2s:.5f}, neural {neural:.5f}, nominal {nom:.5f}; t2s share '
                      f'{share:.2f} ({gain_txt})')
        else:
            learned = {k: v for k, v in m.items() if k not in ('nominal', 'oracle')}
            worst = max(learned, key=lambda k: learned[k]) if learned else None
            harm = (learned[worst] - nom) / nom if worst else math.nan
            claim(f'no learned method > {MAX_HARM_FRACTION:.0%} worse than nominal',
                  harm <= MAX_HARM_FRACTION if have('nominal', *learned) and learned else None,
                  f'worst {worst} {100 * harm:+.1f} % vs nominal {nom:.5f}; {gain_txt}')
    return out


def claims_markdown(claims: list[Claim]) -> str:
    """One Markdown table of claim outcomes."""
    mark = {True: 'holds', False: '**fails**', None: 'incomplete'}
    lines = ['| table | protocol | condition | claim | outcome | numbers |', '|---|---|---|---|---|---|']
    for c in claims:
        lines.append(f'| {c.table} | {c.protocol} | {c.condition} | {c.claim} | {mark[c.holds]} | {c.detail} |')
    held = sum(c.holds is True for c in claims)
    failed = sum(c.holds is False for c in claims)
    return '\n'.join(lines) + f'\n\n{held} hold, {failed} fail, {len(claims) - held - failed} incomplete.\n'
