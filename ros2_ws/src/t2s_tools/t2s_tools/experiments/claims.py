"""The claims, checked cell by cell on the aggregated tables (ROS-free, reads JSON only): the
paper's (:func:`check_claims`) and the 3D quadrotor's (:func:`wind_claims`), as one Markdown table
(:func:`claims_markdown`).

The command line of scripts/check_claims.py checks every table whose results exist: one section
per plant in ``<out>/claims.md`` and all of them in ``<out>/claims.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable

from t2s_common.core.methods import LEARNED_METHODS
from t2s_tools.experiments.tables import (
    DEFAULT_PLANT,
    LEARNED_AND_NOMINAL,
    MIN_GAIN_FRACTION,
    PLANT_TABLES,
    TABLE_DEFS,
    Cell,
    table_def,
)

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
    fallback_steps: int | None = None
    """Control steps the learned methods of the condition flew on the nominal model by the safety
    fallback, over their seeds (None: not recorded). A claim holds for the method alone only
    where this is 0."""

    def to_dict(self) -> dict:
        return asdict(self)


def _means(cells: Iterable[Cell]) -> dict[tuple[str, str], dict[str, float]]:
    out: dict[tuple[str, str], dict[str, float]] = {}
    for c in cells:
        out.setdefault((c.protocol, c.condition), {})[c.method] = c.mean
    return out


def check_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The claims for one table's cells (both protocols, whatever is present); the 3D tables'
    claims are :func:`wind_claims`.

    Scaled, Table 1: t2s lowest of the five learned-or-nominal methods; t2s_no_time and
    t2s_one_scale better than nominal; t2s captures >= MIN_T2S_SHARE of the nominal->oracle gain.
    Scaled, Tables 2, 3, payload: t2s beats nominal and neural (captured share reported).
    Paper protocol, every table: no learned method more than MAX_HARM_FRACTION worse than nominal;
    the oracle's gain over nominal is reported.
    """
    if table_def(table).plant != DEFAULT_PLANT:
        return _with_fallback(wind_claims(table, cells), cells)
    return _with_fallback(_planar_claims(table, cells), cells)


def _with_fallback(claims: list[Claim], cells: list[Cell]) -> list[Claim]:
    """``claims`` with :attr:`Claim.fallback_steps` of the learned cells of their condition."""
    steps: dict[tuple[str, str], int | None] = {}
    for c in cells:
        if c.method not in LEARNED_METHODS:
            continue
        key = (c.protocol, c.condition)
        have = steps.get(key, 0)
        steps[key] = (None if have is None or c.fallback_steps_total is None
                      else have + c.fallback_steps_total)
    for claim in claims:
        claim.fallback_steps = steps.get((claim.protocol, claim.condition))
    return claims


def _planar_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The planar tables' claims (:func:`check_claims`)."""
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
            learned = {k: v for k, v in m.items() if k in LEARNED_METHODS}
            worst = max(learned, key=lambda k: learned[k]) if learned else None
            harm = (learned[worst] - nom) / nom if worst else math.nan
            claim(f'no learned method > {MAX_HARM_FRACTION:.0%} worse than nominal',
                  harm <= MAX_HARM_FRACTION if have('nominal', *learned) and learned else None,
                  f'worst {worst} {100 * harm:+.1f} % vs nominal {nom:.5f}; {gain_txt}')
    return out


#: The 3D tables' claims: the methods that learn, and the share of the oracle's gain t2s must
#: capture in the scenarios of :data:`SHARE_SCENARIOS`.
LEARNED = LEARNED_METHODS
SHARE_SCENARIOS = ('mwi', 'combined')


def wind_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The 3D quadrotor's claims, cell by cell.

    wind: on the circle task t2s has the lowest ē of the learned methods (every scenario); t2s
    beats nominal in every cell; under ``mwi`` and ``combined`` t2s captures at least
    MIN_T2S_SHARE of the nominal->oracle gain (undecidable where the oracle gains no more than
    MIN_GAIN_FRACTION over nominal).
    wind_none: no learned method more than MAX_HARM_FRACTION worse than nominal (every task).
    wind_realtime: 0 deadline misses, per method.
    An incomplete cell makes its claims undecidable (``holds`` None), never a pass.
    """
    out = []
    by_cond: dict[str, dict[str, Cell]] = {}
    for c in cells:
        by_cond.setdefault(c.condition, {})[c.method] = c
    for cond, m in by_cond.items():
        task, _, scenario = cond.partition('/')
        protocol = next(iter(m.values())).protocol

        def claim(name: str, holds: bool | None, detail: str) -> None:
            out.append(Claim(name, table, protocol, cond, holds, detail))

        def mean(name: str) -> float:
            return m[name].mean if name in m else math.nan

        def have(*names: str) -> bool:
            return all(math.isfinite(mean(n)) for n in names)

        nom, orc, t2s = mean('nominal'), mean('oracle'), mean('t2s')
        gain_txt = (f'oracle gains {100 * (nom - orc) / nom:.1f} % over nominal'
                    if have('nominal', 'oracle') else 'oracle incomplete')
        if table == 'wind':
            if task == 'circle':
                rivals = {k: mean(k) for k in LEARNED if k != 't2s' and k in m}
                best = min(rivals, key=rivals.get) if rivals else None
                claim('t2s lowest of the learned methods',
                      t2s < min(rivals.values()) if rivals and have('t2s', *rivals) else None,
                      f't2s {t2s:.5f}, best other {best} {rivals.get(best, math.nan):.5f}')
            claim('t2s beats nominal', t2s < nom if have('t2s', 'nominal') else None,
                  f't2s {t2s:.5f}, nominal {nom:.5f} ({100 * (t2s - nom) / nom:+.1f} %)')
            if scenario in SHARE_SCENARIOS:
                # (a share of a gain within seed noise says nothing, as in the tables)
                ok = have('t2s', 'nominal', 'oracle') and nom - orc > MIN_GAIN_FRACTION * nom
                share = (nom - t2s) / (nom - orc) if ok else math.nan
                claim(f't2s captures >= {MIN_T2S_SHARE:.0%} of the oracle gain',
                      share >= MIN_T2S_SHARE if ok else None,
                      f'share {share:.2f} ({gain_txt})' if ok else
                      f'not decidable: {gain_txt}; t2s {t2s:.5f}')
        elif table == 'wind_none':
            learned = {k: mean(k) for k in LEARNED if k in m}
            worst = max(learned, key=learned.get) if learned else None
            harm = (learned[worst] - nom) / nom if worst else math.nan
            claim(f'no learned method > {MAX_HARM_FRACTION:.0%} worse than nominal',
                  harm <= MAX_HARM_FRACTION if learned and have('nominal', *learned) else None,
                  f'worst {worst} {100 * harm:+.1f} % vs nominal {nom:.5f}; {gain_txt}')
        elif table == 'wind_realtime':
            for name, c in m.items():
                total = c.misses_total
                claim(f'{name}: 0 deadline misses', None if total is None else total == 0,
                      f'{total} misses over seeds {c.seeds}' if total is not None
                      else f'incomplete (missing seeds {c.missing_seeds})')
    return out


def claims_markdown(claims: list[Claim]) -> str:
    """One Markdown table of claim outcomes, with the fallback steps of the learned methods
    behind each (a claim holds for the methods alone where they are 0).
    """
    mark = {True: 'holds', False: '**fails**', None: 'incomplete'}
    lines = ['| table | protocol | condition | claim | outcome | fallback steps | numbers |',
             '|---|---|---|---|---|---|---|']
    for c in claims:
        fallback = 'not recorded' if c.fallback_steps is None else str(c.fallback_steps)
        lines.append(f'| {c.table} | {c.protocol} | {c.condition} | {c.claim} | {mark[c.holds]} '
                     f'| {fallback} | {c.detail} |')
    held = sum(c.holds is True for c in claims)
    failed = sum(c.holds is False for c in claims)
    return '\n'.join(lines) + f'\n\n{held} hold, {failed} fail, {len(claims) - held - failed} incomplete.\n'


def table_claims(out: Path) -> dict[str, list[Claim]]:
    """plant -> the claims of its tables with results in ``out`` (``<stem>.json``), in table order."""
    found: dict[str, list[Claim]] = {}
    for plant, tables in PLANT_TABLES.items():
        for table in tables:
            path = out / f'{TABLE_DEFS[table].stem}.json'
            if path.exists():
                cells = [Cell(**c) for c in json.loads(path.read_text())['cells']]
                found.setdefault(plant, []).extend(check_claims(table, cells))
    return found


def claims_document(found: dict[str, list[Claim]]) -> str:
    """``claims.md``: one section per plant (the planar one as ``### Claims``)."""
    parts = []
    for plant, claims in found.items():
        head = '### Claims' if plant == DEFAULT_PLANT else f'### Claims: {plant}'
        parts.append(f'{head}\n\n{claims_markdown(claims)}')
    return '\n'.join(parts)


def main(argv: list[str] | None = None) -> int:
    """scripts/check_claims.py: exit status 0 whatever the outcome, 2 when no table exists."""
    ap = argparse.ArgumentParser(description='Check the claims, cell by cell, on the tables '
                                             'run_experiment.py wrote.')
    ap.add_argument('--out', default='results', help='directory with the tables\' JSON files')
    ap.add_argument('--json', action='store_true', help='print the claims as JSON lines too')
    args = ap.parse_args(argv)
    out = Path(args.out)
    found = table_claims(out)
    claims = [c for cs in found.values() for c in cs]
    if not claims:
        print(f'check_claims.py: no table results in {out}', file=sys.stderr)
        return 2
    text = claims_document(found)
    (out / 'claims.md').write_text(text)
    (out / 'claims.json').write_text(json.dumps([c.to_dict() for c in claims], indent=1))
    print(text)
    if args.json:
        for c in claims:
            print(json.dumps(c.to_dict()))
    return 0
