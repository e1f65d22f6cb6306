"""Stress: 30 short lockstep episodes back to back, in two stacks at once, under two busy loops.

The paper's methods and the oracle are among them, each stack a sequence of ``run_stack.py
--seeds`` batches on its own private domain. What must hold on a machine whose two
cores are taken by the busy loops: no hang (each batch ends within its timeout), every step of
every episode observed by the monitor and in the recorded log, the end seen on the simulator's
status, every lifecycle request answered the first time, every subscriber of the simulator's
outputs waited for before step 0, and no recorder loss.

Every process spawned here runs on a private ROS domain and is stopped in ``finally``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from t2s_tools.experiments.tables import parse_seeds
from t2s_tools.stack.processes import SCRIPTS

pytestmark = [pytest.mark.nodes, pytest.mark.wallclock]

DURATION_S = 1.0
#: (plant, method, seeds) batches of each stack: 15 episodes each, 30 in all; nominal, t2s and the
#: oracle on both plants and neural on the planar one (the ablations are parameter sets of t2s's
#: nodes), each batch at least three episodes on the same processes.
STACKS = {
    'a': [('planar', 'nominal', '60-63'), ('planar', 'neural', '60-62'), ('planar', 't2s', '60-63'),
          ('planar', 'oracle', '60-63')],
    'b': [('quad3d', 'nominal', '60-64'), ('quad3d', 't2s', '60-64'), ('quad3d', 'oracle', '60-64')],
}
#: Wall time one batch may take on the loaded machine (s): a hang, not a slow batch, exceeds it.
BATCH_TIMEOUT_S = 300.0


def _busy_loops(n: int = 2) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass'],
                             stdin=subprocess.DEVNULL) for _ in range(n)]


def _stack_script(batches: list[tuple[str, str, str]], log_dir) -> list[list[str]]:
    return [[sys.executable, str(SCRIPTS / 'run_stack.py'), '--plant', plant, '--method', method,
             '--seeds', seeds, '--duration', str(DURATION_S), '--json',
             '--log-dir', str(log_dir / f'{plant}-{method}-{seeds}'),
             '--record', str(log_dir / f'{plant}-{method}-{{seed}}.mcap')]
            for plant, method, seeds in batches]


def test_thirty_episodes_in_two_stacks_under_two_busy_loops_lose_nothing(tmp_path):
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    pending = {name: _stack_script(batches, tmp_path / name) for name, batches in STACKS.items()}
    running: dict[str, tuple] = {}
    finished: list[tuple[list[str], int, str, str]] = []
    loops = _busy_loops()
    try:
        while pending or running:
            for name in list(pending):   # each stack starts its next batch once the last ended
                if name not in running:
                    cmd = pending[name].pop(0)
                    if not pending[name]:
                        del pending[name]
                    out = tmp_path / f'{name}-{len(finished)}-{len(running)}'
                    proc = subprocess.Popen(cmd, stdout=open(f'{out}.out', 'w'),  # noqa: SIM115
                                            stderr=open(f'{out}.err', 'w'),  # noqa: SIM115
                                            stdin=subprocess.DEVNULL, env=env)
                    running[name] = (proc, cmd, time.monotonic(), out)
            time.sleep(0.2)
            for name, (proc, cmd, t0, out) in list(running.items()):
                if proc.poll() is None:
                    if time.monotonic() - t0 > BATCH_TIMEOUT_S:
                        pytest.fail(f'hang: {" ".join(cmd[2:9])} did not end within '
                                    f'{BATCH_TIMEOUT_S} s:\n'
                                    f'{Path(f"{out}.err").read_text()[-3000:]}')
                    continue
                del running[name]
                finished.append((cmd, proc.returncode, Path(f'{out}.out').read_text(),
                                 Path(f'{out}.err').read_text()))
    finally:
        for proc, *_ in running.values():
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for loop in loops:
            loop.kill()
            loop.wait()
    n_steps = int(round(DURATION_S * 50))
    episodes = 0
    for cmd, rc, out, err in finished:
        what = ' '.join(cmd[2:9])
        assert rc == 0, f'{what}: exit {rc}\n{err[-3000:]}'
        summaries = [json.loads(ln) for ln in out.splitlines() if ln.startswith('{')]
        assert len(summaries) == len(parse_seeds(cmd[cmd.index('--seeds') + 1])), what
        for s in summaries:
            episodes += 1
            tag = (what, s['seed'])
            assert s['reason'] == 'duration_reached', (tag, s.get('error'))
            assert s['steps'] == s['monitor_steps'] == n_steps, (tag, s['steps'], s['monitor_steps'])
            assert s['steps_source'] == 'log' and s['end_signal'] == 'status', tag
            assert s['lifecycle_resends'] == [], (tag, s['lifecycle_resends'])
            assert s['recorder_lost'] == 0, (tag, s['recorder_lost_topics'])
            # step 0 waited for every subscriber of every simulator output (the handshake counts)
            assert s['sim_unwaited_subscribers'] == 0, tag
            assert s['sim_timeouts'] == 0 and s.get('weight_timeouts', 0) == 0, tag
    assert episodes == 30
