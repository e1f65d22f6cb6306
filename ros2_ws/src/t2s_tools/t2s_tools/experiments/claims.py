"""Command line of scripts/check_claims.py: the claims of every table whose results exist, one
section per plant in ``<out>/claims.md`` and all of them in ``<out>/claims.json`` (ROS-free, reads
JSON only).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from t2s_tools.experiments.tables import (
    DEFAULT_PLANT,
    PLANT_TABLES,
    TABLE_DEFS,
    Cell,
    Claim,
    check_claims,
    claims_markdown,
)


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
