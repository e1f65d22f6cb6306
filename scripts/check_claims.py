#!/usr/bin/env python3
"""Check the paper's claims, cell by cell, on the tables run_experiment.py wrote (no ROS, reads JSON only).

    python scripts/check_claims.py                 # results/table*.json -> results/claims.{md,json}
    python scripts/check_claims.py --out results --json

Exit status 0 whatever the outcome (a failed claim is a finding, not an error); 2 when no table
exists.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from t2s_tools.experiments.tables import TABLES, Cell, check_claims, claims_markdown


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default='results', help='directory with table*.json')
    ap.add_argument('--json', action='store_true', help='print the claims as JSON lines too')
    args = ap.parse_args(argv)
    out = Path(args.out)
    claims = []
    for table in TABLES:
        path = out / f'table{table}.json'
        if path.exists():
            cells = [Cell(**c) for c in json.loads(path.read_text())['cells']]
            claims += check_claims(table, cells)
    if not claims:
        print(f'check_claims.py: no table*.json in {out}', file=sys.stderr)
        return 2
    text = claims_markdown(claims)
    (out / 'claims.md').write_text('### Claims\n\n' + text)
    (out / 'claims.json').write_text(json.dumps([c.to_dict() for c in claims], indent=1))
    print(text)
    if args.json:
        for c in claims:
            print(json.dumps(c.to_dict()))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
