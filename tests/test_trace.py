"""Event traces of the realtime loop (t2s_common.ros.trace) and scripts/trace_misses.py."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from t2s_common.ros.trace import EventTrace

SCRIPT = Path(__file__).resolve().parents[1] / 'scripts' / 'trace_misses.py'
MS = 1_000_000


def test_disabled_without_a_directory(monkeypatch):
    monkeypatch.delenv('T2S_TRACE_DIR', raising=False)
    trace = EventTrace('sim')
    trace.mark('tick', 0)
    assert not trace.enabled and trace.events == [] and trace.write() is None


def _write(directory: Path, node: str, events: list) -> None:
    trace = EventTrace(node, str(directory))
    trace.events = events
    assert Path(trace.write()).exists()


@pytest.mark.wallclock
@pytest.mark.nodes
def test_a_miss_after_a_stall_is_explained(tmp_path):
    # step 1 goes fine; state 2 is published at 41 ms, the controller only takes it at 75 ms:
    # the tick at 61 ms (1 ms behind) finds no command
    _write(tmp_path, 'sim', [(0, 'tick', 0), (MS, 'state_out', 1), (20 * MS, 'tick', 1),
                             (21 * MS, 'state_out', 2), (41 * MS, 'tick', 2),
                             (41 * MS + 10, 'late', 2), (42 * MS, 'state_out', 3)])
    _write(tmp_path, 'controller', [(2 * MS, 'state_in', 1), (3 * MS, 'cmd_out', 1),
                                    (75 * MS, 'state_in', 2), (76 * MS, 'cmd_out', 2)])
    out = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), '--json'],
                         capture_output=True, text=True, timeout=60, check=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report['late'] == 1
    miss = report['misses'][0]
    assert miss['step'] == 2 and miss['state_taken'] is False
    assert abs(miss['window_ms'] - 20.0) < 1e-3 and abs(miss['tick_behind_ms'] - 1.0) < 1e-3
    assert abs(miss['answered_after_ms'] - 35.0) < 1e-3
    assert '--- late step 2' in out.stdout


@pytest.mark.nodes
def test_no_trace_is_an_error(tmp_path):
    out = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 1 and 'no trace events' in out.stderr
