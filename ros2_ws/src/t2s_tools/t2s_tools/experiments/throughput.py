"""Episodes per minute of run_experiment.py on each backend, to size a cluster (scripts/bench_cluster.py).

Runs the same episodes (default: Table 1 under the scaled protocol, one seed: 12 single-episode
groups of 20 s episodes) with ``--backend local --jobs 1`` and ``--jobs 2``, and with
``--backend ray`` on a :class:`LocalCluster` of one node and
of two nodes (one CPU each), each into a fresh ``--out``. Reports the wall time, episodes per
minute and per minute per core, and the per-group cost of Ray over local (Ray, one node of one
CPU, against ``--jobs 1``: the same one-at-a-time schedule). Also the round trip of an empty Ray
task, the floor of that cost.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from t2s_tools.stack.processes import REPO_ROOT

#: GCS port of the head; node i uses BASE_PORT + 10 * i + {1, 2, ...} and its own worker ports.
BASE_PORT = 36379
#: How long a node may take to join (s).
START_TIMEOUT_S = 120.0


class LocalCluster:
    """``n_nodes`` Ray nodes of ``cpus`` CPUs each on this machine, reachable from nowhere else (the
    Ray backend's tests build theirs on it, ``tests/local_cluster.py``). Every node is its own
    ``ray start --block`` process (the head first), all inside one private network namespace that
    has only the loopback interface: whatever Ray binds (its servers listen on all interfaces of
    the namespace) is bound to 127.0.0.1 alone, and nothing in it can reach another host. (Without
    the namespace, Ray 2.61 replaces a node address of 127.0.0.1 by the machine's outward address
    and binds its servers to every interface.) Commands that must talk to the cluster (the driver)
    run in the namespace too (:meth:`command`). The namespace is made with
    ``unshare --net --map-root-user`` (no privileges needed where user namespaces are allowed) and
    is gone once :meth:`stop` has ended every process in it.

    The cluster uses a token of its own (``RAY_AUTH_MODE=token``), fixed ports and a private temp
    directory, and no dashboard. Its workers run at normal priority (``RAY_worker_niceness=0``;
    Ray's default of 15 lets any other load on the machine starve the episodes).
    """

    def __init__(self, n_nodes: int = 2, cpus: int = 1, object_store_bytes: int = 200_000_000,
                 log_dir: Path | None = None) -> None:
        self.n_nodes = n_nodes
        self.cpus = cpus
        self.object_store_bytes = object_store_bytes
        self.temp_dir = Path(tempfile.mkdtemp(prefix='t2s_ray_'))
        self.log_dir = Path(log_dir) if log_dir else self.temp_dir / 'start_logs'
        self.address = f'127.0.0.1:{BASE_PORT}'
        self.env = {**os.environ, 'RAY_AUTH_MODE': 'token', 'RAY_AUTH_TOKEN': secrets.token_hex(24),
                    'RAY_USAGE_STATS_ENABLED': '0', 'RAY_ADDRESS': self.address,
                    'RAY_worker_niceness': '0'}
        self._holder: subprocess.Popen | None = None
        self.nodes: list[subprocess.Popen] = []

    # -- namespace ------------------------------------------------------------------------------
    def _open_namespace(self) -> None:
        self._holder = subprocess.Popen(
            ['unshare', '--net', '--map-root-user', '--', 'sh', '-c',
             'ip link set lo up && echo up && exec sleep 86400'],
            stdout=subprocess.PIPE, text=True, start_new_session=True)
        line = self._holder.stdout.readline().strip()
        if line != 'up':
            self._holder.kill()
            raise RuntimeError('could not make a network namespace (unshare --net --map-root-user)')

    def command(self, cmd: list[str]) -> list[str]:
        """``cmd`` run inside the cluster's network namespace."""
        return ['nsenter', f'--target={self._holder.pid}', '--user', '--net',
                '--preserve-credentials', '--', *cmd]

    def namespace_pids(self) -> list[int]:
        """Every process in the cluster's network namespace but the holder."""
        try:
            ns = os.readlink(f'/proc/{self._holder.pid}/ns/net')
        except OSError:
            return []
        out = []
        for entry in os.listdir('/proc'):
            if entry.isdigit() and int(entry) != self._holder.pid:
                try:
                    if os.readlink(f'/proc/{entry}/ns/net') == ns:
                        out.append(int(entry))
                except OSError:
                    continue
        return out

    # -- nodes ----------------------------------------------------------------------------------
    def _start_args(self, index: int) -> list[str]:
        base = BASE_PORT + 10 * index
        workers = BASE_PORT + 100 + 100 * index
        args = [str(Path(sys.executable).parent / 'ray'), 'start', '--block',
                '--node-ip-address', '127.0.0.1', '--num-cpus', str(self.cpus),
                '--temp-dir', str(self.temp_dir), '--disable-usage-stats',
                '--object-store-memory', str(self.object_store_bytes),
                '--object-manager-port', str(base + 1), '--node-manager-port', str(base + 2),
                '--dashboard-agent-listen-port', str(base + 3),
                '--dashboard-agent-grpc-port', str(base + 4),
                '--runtime-env-agent-port', str(base + 5), '--metrics-export-port', str(base + 6),
                '--min-worker-port', str(workers), '--max-worker-port', str(workers + 99)]
        if index == 0:
            return args + ['--head', '--port', str(BASE_PORT), '--include-dashboard=false']
        return args + ['--address', self.address]

    def _alive_nodes(self) -> int:
        probe = ('import ray; ray.init(address="auto", log_to_driver=False); '
                 'print(sum(1 for n in ray.nodes() if n["Alive"]))')
        proc = subprocess.run(self.command([sys.executable, '-c', probe]), capture_output=True,
                              text=True, env=self.env, timeout=60)
        try:
            return int(proc.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return 0

    def start(self) -> LocalCluster:
        """Open the namespace, start the head and the other nodes, wait until all have joined."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._open_namespace()
        try:
            for index in range(self.n_nodes):
                log = open(self.log_dir / f'node{index}.log', 'w')  # noqa: SIM115 - the child's
                self.nodes.append(subprocess.Popen(self.command(self._start_args(index)),
                                                   stdout=log, stderr=subprocess.STDOUT,
                                                   env=self.env, start_new_session=True))
                log.close()
                deadline = time.monotonic() + START_TIMEOUT_S
                while self._alive_nodes() < index + 1:
                    if time.monotonic() > deadline or self.nodes[-1].poll() is not None:
                        raise RuntimeError(f'Ray node {index} did not start; see '
                                           f'{self.log_dir / f"node{index}.log"}')
                    time.sleep(1.0)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """End every node (SIGTERM: ``ray start --block`` stops its node), then SIGKILL whatever
        is left in the namespace, the holder last; remove the temp directory.
        """
        for proc in reversed(self.nodes):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.nodes):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._holder is not None:
            for _ in range(3):
                pids = self.namespace_pids()
                if not pids:
                    break
                for pid in pids:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except OSError:
                        pass
                time.sleep(0.5)
            self._holder.kill()
            self._holder.wait()
            self._holder.stdout.close()
        shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> LocalCluster:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()



EMPTY_TASK_PROBE = '''
import time, ray
ray.init(address="auto", log_to_driver=False)
@ray.remote(num_cpus=1)
def nothing():
    return 0
ray.get(nothing.remote())
t0 = time.perf_counter()
for _ in range(20):
    ray.get(nothing.remote())
print((time.perf_counter() - t0) / 20 * 1e3)
'''


def _run(args: list[str], out: Path, wrap=lambda c: c, env=None) -> tuple[float, int, int]:
    """Wall time, episodes completed and episodes failed of one run_experiment.py call."""
    cmd = wrap([sys.executable, str(REPO_ROOT / 'scripts' / 'run_experiment.py'), *args,
                '--out', str(out), '--no-figures'])
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.monotonic() - t0
    failed = proc.stderr.count('\nFAILED ')
    if proc.returncode != 0 and not failed:
        raise RuntimeError(f'{" ".join(cmd)} failed:\n{proc.stderr[-3000:]}')
    return wall, len(list((out / 'episodes').glob('*.json'))), failed


def measure(args: list[str], configs: list[str]) -> dict:
    """Wall time and episodes per minute of each config ('local1', 'local2', 'ray1', 'ray2')."""
    out: dict[str, dict] = {}
    base = Path(tempfile.mkdtemp(prefix='t2s_bench_cluster_'))
    for name in configs:
        if name.startswith('local'):
            jobs = int(name[-1])
            wall, n, failed = _run([*args, '--jobs', str(jobs)], base / name)
            cores = jobs
        else:
            nodes = int(name[-1])
            with LocalCluster(n_nodes=nodes, cpus=1) as cluster:
                wall, n, failed = _run([*args, '--backend', 'ray', '--address', cluster.address],
                               base / name, wrap=cluster.command, env=cluster.env)
                if nodes == 1:
                    probe = subprocess.run(cluster.command([sys.executable, '-c', EMPTY_TASK_PROBE]),
                                           capture_output=True, text=True, env=cluster.env)
                    out['empty_task_ms'] = float(probe.stdout.strip().splitlines()[-1])
            cores = nodes
        out[name] = {'wall_s': wall, 'episodes': n, 'failed': failed,
                     'episodes_per_min': 60.0 * n / wall,
                     'episodes_per_min_per_core': 60.0 * n / wall / cores}
        print(json.dumps({name: out[name]}), file=sys.stderr, flush=True)
    if 'local1' in out and 'ray1' in out:
        groups = out['local1']['episodes'] + out['local1']['failed']  # one seed: one per group
        out['ray_overhead_s_per_group'] = (out['ray1']['wall_s'] - out['local1']['wall_s']) / groups
    return out


def main(argv: list[str] | None = None) -> int:
    """scripts/bench_cluster.py."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--table', default='1')
    ap.add_argument('--seeds', default='42')
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--configs', nargs='+', default=['local1', 'local2', 'ray1', 'ray2'],
                    choices=('local1', 'local2', 'ray1', 'ray2'))
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args(argv)
    run_args = ['--table', args.table, '--protocol', 'scaled', '--seeds', args.seeds,
                '--duration', str(args.duration)]
    result = {'args': run_args, **measure(run_args, args.configs)}
    if args.json:
        print(json.dumps(result))
    else:
        for name in args.configs:
            r = result[name]
            print(f'{name}: {r["episodes"]} episodes in {r["wall_s"]:.0f} s, '
                  f'{r["episodes_per_min"]:.2f} episodes/min, {r["episodes_per_min_per_core"]:.2f} per core')
        for key in ('ray_overhead_s_per_group', 'empty_task_ms'):
            if key in result:
                print(f'{key}: {result[key]:.3f}')
    return 0
