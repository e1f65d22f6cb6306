"""scripts/sweep.py --through stack: method variants reach the nodes (T2S_METHODS_FILE) and give
the reference loop's numbers."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from t2s_tools.stack.processes import REPO_ROOT

pytestmark = pytest.mark.nodes

ARGS = ['--methods', 't2s', '--set', 'schedules.fast.iterations=5,20', '--conditions',
        'stabilization/linear', '--seeds', '42', '--duration', '2']


def _sweep(out, *extra):
    proc = subprocess.run([sys.executable, str(REPO_ROOT / 'scripts' / 'sweep.py'), *ARGS,
                           '--out', str(out), '--json', *extra], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith('{')]
    return {(r['method'], r['variant']): r for r in rows}, json.loads((out / 'sweep.json').read_text())


def test_a_stack_sweep_matches_the_reference_loop(tmp_path):
    stack, table = _sweep(tmp_path / 'stack', '--through', 'stack', '--jobs', '2')
    reference, _ = _sweep(tmp_path / 'reference', '--through', 'reference')
    assert len(stack) == len(reference) == 4            # two t2s variants, nominal, oracle
    for key, row in stack.items():
        assert row['ok'] and row['steps'] == 100
        assert row['mean_error'] == pytest.approx(reference[key]['mean_error'], rel=1e-9), key
    variants = [v for m, v in stack if m == 't2s']
    assert len(set(variants)) == 2 and all(variants)
    assert stack[('t2s', variants[0])]['mean_error'] != stack[('t2s', variants[1])]['mean_error']
    for v in variants:                                  # the methods file each variant ran with
        assert (tmp_path / 'stack' / 'variants' / f'{v}.yaml').exists()
    assert [r['method'] for r in table['rows']] == ['t2s', 't2s', 'nominal', 'oracle']
