"""The claims, checked cell by cell on the aggregated tables (ROS-free, reads JSON only): the
paper's (:func:`check_claims`), the 3D quadrotor's (:func:`wind_claims`) and the methods table's
(:func:`methods_claims`), as one Markdown table (:func:`claims_markdown`).

A claim about a learned method also says whether it holds with 0 fallback steps (behind the
safety net, without the net having flown a step) and whether it holds for the method alone: decided
again on the table's rows alone (:attr:`~t2s_tools.experiments.tables.TableDef.alone`, the nominal
fallback disabled), 'not run' where those rows have no results.

The command line of scripts/check_claims.py checks every table whose results exist: one section
per plant in ``<out>/claims.md`` and all of them in ``<out>/claims.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterable

from t2s_common.core.methods import LEARNED_METHODS
from t2s_tools.experiments.tables import (
    DEFAULT_PLANT,
    LEARNED_AND_NOMINAL,
    MIN_GAIN_FRACTION,
    TABLE_DEFS,
    TABLE_GROUPS,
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
    methods: tuple[str, ...] = ()
    """The methods whose cells decide it."""
    fallback_steps: int | None = None
    """Control steps its learned methods flew on the nominal model by the safety fallback, over
    their seeds (None: not recorded, or no learned method in :attr:`methods`)."""
    without_fallback: bool | None = None
    """Holds with 0 fallback steps: it holds and :attr:`fallback_steps` is 0 (False where it fails
    or the fallback flew; None: undecided, not recorded or not about a learned method)."""
    alone: str = 'n/a'
    """Its outcome on the rows alone: 'holds', 'fails', 'incomplete', 'not run' (a learned method
    of it has no results alone) or 'n/a' (not about a learned method)."""
    holds_alone: bool | None = None
    """:attr:`holds` on the rows alone (None: see :attr:`alone`)."""
    alone_detail: str = ''
    """:attr:`detail` on the rows alone."""

    @property
    def learned(self) -> tuple[str, ...]:
        """The learned methods of :attr:`methods`."""
        return tuple(m for m in self.methods if m in LEARNED_METHODS)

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
    A claim about a learned method gets its fallback steps and its outcome alone
    (:func:`_with_fallback`, :func:`_alone`).
    """
    decide = (methods_claims if table in TABLE_GROUPS['methods'] else
              wind_claims if table_def(table).plant != DEFAULT_PLANT else _planar_claims)
    net = [c for c in cells if c.fallback]
    claims = _with_fallback(decide(table, net), net)
    return _alone(claims, decide, table, net, [c for c in cells if not c.fallback])


def _with_fallback(claims: list[Claim], cells: list[Cell]) -> list[Claim]:
    """``claims`` with :attr:`Claim.fallback_steps` and :attr:`Claim.without_fallback` from the
    cells (behind the net) of their learned methods.
    """
    by = {(c.protocol, c.condition, c.method): c for c in cells}
    for claim in claims:
        steps = [getattr(by.get((claim.protocol, claim.condition, m)), 'fallback_steps_total', None)
                 for m in claim.learned]
        claim.fallback_steps = sum(steps) if steps and None not in steps else None
        if claim.holds is False and claim.learned:
            claim.without_fallback = False
        elif claim.holds is True and claim.fallback_steps is not None:
            claim.without_fallback = claim.fallback_steps == 0
    return claims


def _alone(claims: list[Claim], decide, table: str, net: list[Cell],
           alone: list[Cell]) -> list[Claim]:
    """``claims`` with their outcome alone: decided by ``decide`` again on ``net`` with the
    learned cells replaced by those of ``alone`` (a learned method without them: not run).
    """
    by = {(c.protocol, c.condition, c.method): c for c in alone}
    cells = [by.get((c.protocol, c.condition, c.method), replace(c, mean=math.nan, misses_total=None))
             if c.method in LEARNED_METHODS else c for c in net]
    outcome = {(c.claim, c.protocol, c.condition): c for c in decide(table, cells)} if by else {}
    word = {True: 'holds', False: 'fails', None: 'incomplete'}
    for claim in claims:
        if not claim.learned:
            continue
        ran = all(by.get((claim.protocol, claim.condition, m)) is not None
                  and by[(claim.protocol, claim.condition, m)].seeds for m in claim.learned)
        other = outcome.get((claim.claim, claim.protocol, claim.condition))
        if not ran or other is None:
            claim.alone = 'not run'
            continue
        claim.holds_alone, claim.alone, claim.alone_detail = other.holds, word[other.holds], other.detail
    return claims


def _planar_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The planar tables' claims (:func:`check_claims`)."""
    out = []
    for (protocol, cond), m in _means(cells).items():
        def claim(name: str, holds: bool | None, detail: str, methods: tuple[str, ...]) -> None:
            out.append(Claim(name, table, protocol, cond, holds, detail, methods))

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
                      f't2s {t2s:.5f}, best other {best_rival} {rivals.get(best_rival, math.nan):.5f}',
                      ('t2s', *rivals))
                for name in ('t2s_no_time', 't2s_one_scale'):
                    v = m.get(name, math.nan)
                    claim(f'{name} better than nominal', v < nom if have(name, 'nominal') else None,
                          f'{name} {v:.5f}, nominal {nom:.5f}', (name, 'nominal'))
                claim(f't2s captures >= {MIN_T2S_SHARE:.0%} of the gain',
                      share >= MIN_T2S_SHARE if have('nominal', 'oracle', 't2s') else None,
                      f'share {share:.2f} ({gain_txt})', ('t2s', 'nominal', 'oracle'))
            else:
                neural = m.get('neural', math.nan)
                claim('t2s beats nominal and neural',
                      t2s < min(nom, neural) if have('t2s', 'nominal', 'neural') else None,
                      f't2s {t2s:.5f}, neural {neural:.5f}, nominal {nom:.5f}; t2s share '
                      f'{share:.2f} ({gain_txt})', ('t2s', 'neural', 'nominal', 'oracle'))
        else:
            learned = {k: v for k, v in m.items() if k in LEARNED_METHODS}
            worst = max(learned, key=lambda k: learned[k]) if learned else None
            harm = (learned[worst] - nom) / nom if worst else math.nan
            claim(f'no learned method > {MAX_HARM_FRACTION:.0%} worse than nominal',
                  harm <= MAX_HARM_FRACTION if have('nominal', *learned) and learned else None,
                  f'worst {worst} {100 * harm:+.1f} % vs nominal {nom:.5f}; {gain_txt}',
                  ('nominal', *learned))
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
    for cond, m in _by_condition(cells).items():
        task, _, scenario = cond.partition('/')
        protocol = next(iter(m.values())).protocol

        def claim(name: str, holds: bool | None, detail: str, methods: tuple[str, ...]) -> None:
            out.append(Claim(name, table, protocol, cond, holds, detail, methods))

        def mean(name: str) -> float:
            return _mean(m, name)

        def have(*names: str) -> bool:
            return all(math.isfinite(mean(n)) for n in names)

        nom, t2s = mean('nominal'), mean('t2s')
        if table == 'wind':
            if task == 'circle':
                rivals = {k: mean(k) for k in LEARNED if k != 't2s' and k in m}
                best = min(rivals, key=rivals.get) if rivals else None
                claim('t2s lowest of the learned methods',
                      t2s < min(rivals.values()) if rivals and have('t2s', *rivals) else None,
                      f't2s {t2s:.5f}, best other {best} {rivals.get(best, math.nan):.5f}',
                      ('t2s', *rivals))
            claim(*_beats_nominal(m, 't2s'))
            if scenario in SHARE_SCENARIOS:
                claim(*_captures(m, 't2s', MIN_T2S_SHARE))
        elif table == 'wind_none':
            learned = {k: mean(k) for k in LEARNED if k in m}
            worst = max(learned, key=learned.get) if learned else None
            harm = (learned[worst] - nom) / nom if worst else math.nan
            claim(f'no learned method > {MAX_HARM_FRACTION:.0%} worse than nominal',
                  harm <= MAX_HARM_FRACTION if learned and have('nominal', *learned) else None,
                  f'worst {worst} {100 * harm:+.1f} % vs nominal {nom:.5f}; {_gain_txt(m)}',
                  ('nominal', *learned))
        elif table == 'wind_realtime':
            for name, c in m.items():
                claim(*_no_misses(name, c))
    return out


#: The methods table's claims: the share of the oracle's gain dob must capture under
#: :data:`SHARE_SCENARIOS`, the methods that must beat nominal in every wind cell, and how much
#: worse at least nominal must fly on the circle under ``strong`` than without wind.
MIN_DOB_SHARE = 0.5
BEAT_NOMINAL_METHODS = ('ssi', 'stgp')
STRONG_WIND_FACTOR = 2.0


def methods_claims(table: str, cells: list[Cell]) -> list[Claim]:
    """The methods table's claims, cell by cell (its parts, :data:`TABLE_GROUPS` ``methods``).

    methods_quad3d: under ``mwi`` and ``combined`` dob captures at least MIN_DOB_SHARE of the
    nominal->oracle gain (undecidable where the oracle gains no more than MIN_GAIN_FRACTION); in
    every wind cell (every scenario but ``none``) each of BEAT_NOMINAL_METHODS beats nominal; on
    the circle nominal's ē under ``strong`` is at least STRONG_WIND_FACTOR times its ē without
    wind (the claim sits in the ``strong`` cell). methods_realtime: 0 deadline misses, per
    method. methods_planar: none. An incomplete cell makes its claims undecidable.
    """
    out = []
    by_cond = _by_condition(cells)
    for cond, m in by_cond.items():
        task, _, scenario = cond.partition('/')
        found = []
        if table == 'methods_realtime':
            found = [_no_misses(name, c) for name, c in m.items()]
        elif table == 'methods_quad3d' and scenario != 'none':
            if scenario in SHARE_SCENARIOS:
                found.append(_captures(m, 'dob', MIN_DOB_SHARE))
            found += [_beats_nominal(m, name) for name in BEAT_NOMINAL_METHODS]
            if scenario == 'strong' and task == 'circle':
                found.append(_strong_wind(m, by_cond.get(f'{task}/none', {})))
        protocol = next(iter(m.values())).protocol
        out += [Claim(name, table, protocol, cond, holds, detail, methods)
                for name, holds, detail, methods in found]
    return out


def _by_condition(cells: Iterable[Cell]) -> dict[str, dict[str, Cell]]:
    by_cond: dict[str, dict[str, Cell]] = {}
    for c in cells:
        by_cond.setdefault(c.condition, {})[c.method] = c
    return by_cond


def _mean(m: dict[str, Cell], name: str) -> float:
    return m[name].mean if name in m else math.nan


def _gain_txt(m: dict[str, Cell]) -> str:
    nom, orc = _mean(m, 'nominal'), _mean(m, 'oracle')
    if not (math.isfinite(nom) and math.isfinite(orc)):
        return 'oracle incomplete'
    return f'oracle gains {100 * (nom - orc) / nom:.1f} % over nominal'


ClaimArgs = tuple[str, bool | None, str, tuple[str, ...]]
"""A claim's name, outcome, numbers and methods (:class:`Claim`'s first fields but the place)."""


def _beats_nominal(m: dict[str, Cell], method: str) -> ClaimArgs:
    """``method`` has a lower ē than nominal in the cell ``m`` (method -> cell)."""
    ours, nom = _mean(m, method), _mean(m, 'nominal')
    ok = math.isfinite(ours) and math.isfinite(nom)
    return (f'{method} beats nominal', ours < nom if ok else None,
            f'{method} {ours:.5f}, nominal {nom:.5f} ({100 * (ours - nom) / nom:+.1f} %)',
            (method, 'nominal'))


def _captures(m: dict[str, Cell], method: str, share_min: float) -> ClaimArgs:
    """``method`` captures at least ``share_min`` of the nominal->oracle gain in the cell ``m``
    (undecidable where the oracle gains no more than MIN_GAIN_FRACTION over nominal: a share of
    a gain within seed noise says nothing, as in the tables).
    """
    ours, nom, orc = _mean(m, method), _mean(m, 'nominal'), _mean(m, 'oracle')
    ok = all(math.isfinite(v) for v in (ours, nom, orc)) and nom - orc > MIN_GAIN_FRACTION * nom
    share = (nom - ours) / (nom - orc) if ok else math.nan
    return (f'{method} captures >= {share_min:.0%} of the oracle gain',
            share >= share_min if ok else None,
            f'share {share:.2f} ({_gain_txt(m)})' if ok else
            f'not decidable: {_gain_txt(m)}; {method} {ours:.5f}', (method, 'nominal', 'oracle'))


def _no_misses(name: str, c: Cell) -> ClaimArgs:
    """The cell ``c`` of method ``name`` has 0 deadline misses over its seeds."""
    total = c.misses_total
    return (f'{name}: 0 deadline misses', None if total is None else total == 0,
            f'{total} misses over seeds {c.seeds}' if total is not None
            else f'incomplete (missing seeds {c.missing_seeds})', (name,))


def _strong_wind(strong: dict[str, Cell], calm: dict[str, Cell]) -> ClaimArgs:
    """Nominal's ē under ``strong`` is at least STRONG_WIND_FACTOR times its ē without wind."""
    windy, still = _mean(strong, 'nominal'), _mean(calm, 'nominal')
    ok = math.isfinite(windy) and math.isfinite(still) and still > 0
    ratio = windy / still if ok else math.nan
    return (f'nominal: ē under strong >= {STRONG_WIND_FACTOR:g}x without wind',
            ratio >= STRONG_WIND_FACTOR if ok else None,
            f'nominal {windy:.5f} under strong, {still:.5f} without wind (x{ratio:.2f})',
            ('nominal',))


def _without_fallback(c: Claim) -> str:
    """The claim's 'with 0 fallback steps' cell."""
    if not c.learned:
        return 'n/a'
    if c.holds is None:
        return 'incomplete'
    if c.holds is False:
        return 'no (fails)'
    if c.fallback_steps is None:
        return 'not recorded'
    return 'yes' if c.fallback_steps == 0 else f'no ({c.fallback_steps} steps)'


def claims_markdown(claims: list[Claim]) -> str:
    """One Markdown table of claim outcomes behind the safety net, the fallback steps of the
    learned methods behind each, whether it holds with 0 of them, and its outcome alone.
    """
    mark = {True: 'holds', False: '**fails**', None: 'incomplete'}
    lines = ['| table | protocol | condition | claim | outcome | fallback steps | with 0 fallback '
             'steps | alone | numbers | numbers alone |', '|---|---|---|---|---|---|---|---|---|---|']
    for c in claims:
        fallback = ('n/a' if not c.learned else
                    'not recorded' if c.fallback_steps is None else str(c.fallback_steps))
        alone = '**fails**' if c.alone == 'fails' else c.alone
        lines.append(f'| {c.table} | {c.protocol} | {c.condition} | {c.claim} | {mark[c.holds]} '
                     f'| {fallback} | {_without_fallback(c)} | {alone} | {c.detail} '
                     f'| {c.alone_detail} |')
    held = sum(c.holds is True for c in claims)
    failed = sum(c.holds is False for c in claims)
    learned = [c for c in claims if c.learned]
    clean = sum(c.without_fallback is True for c in learned)
    alone = sum(c.holds_alone is True for c in learned)
    decided = sum(c.holds_alone is not None for c in learned)
    return ('\n'.join(lines) + f'\n\n{held} hold, {failed} fail, {len(claims) - held - failed} '
            f'incomplete. Of the {len(learned)} about learned methods: {clean} hold with 0 '
            f'fallback steps; alone, {alone} of the {decided} decided hold.\n')


def table_claims(out: Path) -> dict[str, list[Claim]]:
    """plant -> the claims of its tables with results in ``out`` (``<stem>.json``), in table order
    (the parts of a group, :data:`TABLE_GROUPS`, after the plant's own tables).
    """
    found: dict[str, list[Claim]] = {}
    for table, tdef in TABLE_DEFS.items():
        path = out / f'{tdef.stem}.json'
        if path.exists():
            cells = [Cell(**c) for c in json.loads(path.read_text())['cells']]
            found.setdefault(tdef.plant, []).extend(check_claims(table, cells))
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
