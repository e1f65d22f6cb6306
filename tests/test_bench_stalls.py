"""scripts/bench_stalls.py: one probe per CPU, the JSON the performance notes quote."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.nodes, pytest.mark.wallclock]

SCRIPT = Path(__file__).resolve().parents[1] / 'scripts' / 'bench_stalls.py'


def test_one_probe_per_cpu_and_the_json_is_the_last_line():
    out = subprocess.run([sys.executable, str(SCRIPT), '--duration', '0.5', '--threshold-ms', '0.5',
                          '--json'], capture_output=True, text=True, timeout=60, check=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(report['cpus']) == {str(c) for c in os.sched_getaffinity(0)}
    for entry in report['cpus'].values():
        assert entry['policy'] in ('fifo', 'other')
        counts = [entry['gaps_over_ms'][k] for k in ('2', '5', '10', '20', '50')]
        assert counts == sorted(counts, reverse=True) and counts[0] <= entry['gaps']
        assert (entry['gaps'] == 0) == (entry['max_ms'] == 0.0)
