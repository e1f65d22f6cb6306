"""run_experiment.py --backend ray on a real two-node Ray cluster on this machine.

Two ``ray start`` nodes (one CPU each) in a private network namespace with only the loopback
interface (:class:`local_cluster.LocalCluster`) run Table 1's stabilization/periodic column for one
seed (four of its methods, learned and not, 2 s episodes). Per-episode ē must be bit-identical to
the ROS-free reference loop's (what ``--backend local`` gives), both nodes must have run episodes,
and a task whose Ray worker is killed mid-episode must be retried so that the column completes. A
second, short run writes the logs straight into a shared ``--out`` and reruns only the episodes
that are missing.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip('ray')

from local_cluster import LocalCluster  # noqa: E402

from t2s_tools.stack.processes import REPO_ROOT  # noqa: E402

pytestmark = pytest.mark.nodes

PY = sys.executable
#: One column of Table 1 (four methods behind the fallback, one seed): one group, one task each,
#: two for each node. The other methods and the learned rows alone are the same kind of episode.
CONDITION = 'stabilization/periodic'
SEED, DURATION_S = 42, 2.0
METHODS = ('nominal', 'neural', 't2s', 'oracle')
ARGS = ['--table', '1', '--protocol', 'scaled', '--seeds', str(SEED), '--duration', str(DURATION_S),
        '--conditions', CONDITION, '--methods', *METHODS, '--fallback', 'on', '--no-figures',
        '--timeout', '240']
N_EPISODES = len(METHODS)


def _experiment(out: Path, *extra: str, wrap=lambda cmd: cmd, env=None) -> subprocess.CompletedProcess:
    cmd = wrap([PY, str(REPO_ROOT / 'scripts' / 'run_experiment.py'), *ARGS, '--out', str(out), *extra])
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)


def _results(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / 'episodes').glob('*.json'))}


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                stat = Path(f'/proc/{entry}/stat').read_text()
            except OSError:
                continue
            if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes().decode(errors='replace').split('\0')
    except OSError:
        return []


class Killer(threading.Thread):
    """Kills (SIGKILL) the first Ray worker found running a group task whose run_stack child has
    been up for ``after_s``; remembers its pid and the episode it was running.
    """

    def __init__(self, pids, after_s: float = 3.0) -> None:
        super().__init__(daemon=True)
        self.pids, self.after_s = pids, after_s
        self.killed: tuple[int, str] | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        seen: dict[int, float] = {}
        while not self.stop.is_set() and self.killed is None:
            for pid in self.pids():
                if not (_cmdline(pid) or [''])[0].startswith('ray::group_task'):
                    continue
                for child in _children(pid):
                    cmd = _cmdline(child)
                    if not any(arg.endswith('run_stack.py') for arg in cmd):
                        continue
                    first = seen.setdefault(child, time.monotonic())
                    if time.monotonic() - first >= self.after_s:
                        record = Path(cmd[cmd.index('--record') + 1]).stem
                        try:
                            os.kill(pid, signal.SIGKILL)
                        except ProcessLookupError:   # its task just ended: try the next one
                            continue
                        self.killed = (pid, record)
                        return
            time.sleep(0.2)


def _reference() -> dict[str, float]:
    """ē of each method's episode of the column in the reference loop (a lockstep stack episode's
    to the bit; the column's condition is run_stack.py's default)."""
    from reference_support import reference_episode

    return {m: reference_episode(m, SEED, DURATION_S).mean_error for m in METHODS}


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """Table 1's column (one seed, 2 s) in the reference loop and on the two-node cluster with
    one worker killed."""
    base = tmp_path_factory.mktemp('ray_backend')
    cluster = LocalCluster(n_nodes=2, cpus=1, log_dir=base / 'ray_start_logs')
    cluster.start()
    try:
        bound = (cluster.interfaces(), cluster.listening())
        killer = Killer(cluster.namespace_pids)
        killer.start()
        remote = _experiment(base / 'ray', '--backend', 'ray', '--address', cluster.address,
                             wrap=cluster.command, env=cluster.env)
        killer.stop.set()
        killer.join()
        # Shared logs: drop two finished episodes, rerun; only those two run, into --out itself.
        shared = base / 'shared'
        shutil.copytree(base / 'ray', shared)
        dropped = sorted(_results(shared))[:2]
        for key in dropped:
            (shared / 'episodes' / f'{key}.json').unlink()
            (shared / 'logs' / f'{key}.mcap').unlink()
        rerun = _experiment(shared, '--backend', 'ray', '--address', cluster.address,
                            '--logs', 'shared', wrap=cluster.command, env=cluster.env)
    finally:
        cluster.stop()
    return {'base': base, 'reference': _reference(), 'remote': remote, 'killed': killer.killed,
            'bound': bound, 'rerun': rerun, 'dropped': dropped, 'left': cluster.namespace_pids()}


def test_ray_episodes_are_bit_identical_to_the_reference_loop(runs):
    assert runs['remote'].returncode == 0, runs['remote'].stderr[-3000:]
    remote = _results(runs['base'] / 'ray')
    assert len(remote) == N_EPISODES
    assert sorted(res['method'] for res in remote.values()) == sorted(METHODS)
    for key, res in remote.items():
        assert res['ok'] and res['steps'] == 100
        assert res['mean_error'] == runs['reference'][res['method']], key   # bit for bit
        assert (runs['base'] / 'ray' / 'logs' / f'{key}.mcap').stat().st_size > 0   # returned
    table = json.loads((runs['base'] / 'ray' / 'table1.json').read_text())
    cells = [c for c in table['cells'] if c['condition'] == CONDITION and c['fallback']]
    flown = [c for c in cells if c['method'] in METHODS]
    assert len(flown) == N_EPISODES and all(not c['missing_seeds'] for c in flown)
    assert all(c['missing_seeds'] == [SEED] for c in cells if c['method'] not in METHODS)
    alone = [c for c in table['cells'] if c['condition'] == CONDITION and not c['fallback']]
    assert alone and all(c['missing_seeds'] == [SEED] for c in alone)   # not run: incomplete


def test_both_nodes_ran_episodes(runs):
    hosts = [r['host'] for r in _results(runs['base'] / 'ray').values()]
    assert len({h['ray_node_id'] for h in hosts}) == 2
    assert all(h['ray_task_id'] and h['pid'] for h in hosts)


def test_a_killed_task_is_retried_and_the_table_completes(runs):
    assert runs['killed'] is not None, 'no running task was found to kill'
    pid, key = runs['killed']
    res = _results(runs['base'] / 'ray')[key]
    assert res['ok'] and res['host']['pid'] != pid     # run again, by another worker


def test_the_cluster_is_bound_to_loopback_only_and_leaves_nothing(runs):
    interfaces, listening = runs['bound']
    assert interfaces == ['lo'] and listening
    assert all(addr.rsplit(':', 1)[0] in ('127.0.0.1', '[::ffff:127.0.0.1]', '[::1]')
               for addr in listening), listening
    assert runs['left'] == []


def test_shared_logs_and_rerun_only_the_missing_episodes(runs):
    assert runs['rerun'].returncode == 0, runs['rerun'].stderr[-3000:]
    shared = runs['base'] / 'shared'
    ran = [ln for ln in runs['rerun'].stderr.splitlines() if ' ok ē=' in ln]
    skipped = [ln for ln in runs['rerun'].stderr.splitlines() if ' skip ē=' in ln]
    assert len(ran) == 2 and len(skipped) == N_EPISODES - 2
    for key in runs['dropped']:
        assert (shared / 'logs' / f'{key}.mcap').stat().st_size > 0
        res = _results(shared)[key]
        assert res['mean_error'] == runs['reference'][res['method']], key
    assert not list((shared / 'logs').glob('.*.part'))
