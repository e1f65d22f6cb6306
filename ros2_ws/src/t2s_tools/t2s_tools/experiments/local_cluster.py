"""A Ray cluster of several nodes on this machine, reachable from nowhere else (tests, benchmarks).

Every node is its own ``ray start --block`` process (the head first), all inside one private
network namespace that has only the loopback interface: whatever Ray binds (its servers listen on
all interfaces of the namespace) is bound to 127.0.0.1 alone, and nothing in it can reach another
host. (Without the namespace, Ray 2.61 replaces a node address of 127.0.0.1 by the machine's
outward address and binds its servers to every interface.) Commands that must talk to the
cluster - the driver - run in the namespace too (:meth:`LocalCluster.command`). The namespace is
made with ``unshare --net --map-root-user`` (no privileges needed where user namespaces are
allowed) and is gone once :meth:`LocalCluster.stop` has ended every process in it.

The cluster uses a token of its own (``RAY_AUTH_MODE=token``), fixed ports and a private temp
directory, and no dashboard. Its workers run at normal priority (``RAY_worker_niceness=0``; Ray's
default of 15 lets any other load on the machine starve the episodes).
"""
from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: GCS port of the head; node i uses BASE_PORT + 10 * i + {1, 2, ...} and its own worker ports.
BASE_PORT = 36379
#: How long a node may take to join (s).
START_TIMEOUT_S = 120.0


class LocalCluster:
    """``n_nodes`` Ray nodes of ``cpus`` CPUs each in a private network namespace."""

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

    def interfaces(self) -> list[str]:
        """Network interfaces inside the namespace (only ``lo``)."""
        text = subprocess.run(self.command(['ip', '-o', 'link']), capture_output=True, text=True,
                              check=True).stdout
        return [line.split(':')[1].strip() for line in text.splitlines() if ':' in line]

    def listening(self) -> list[str]:
        """Local addresses of the TCP sockets listening inside the namespace."""
        text = subprocess.run(self.command(['ss', '-Hltn']), capture_output=True, text=True,
                              check=True).stdout
        return [line.split()[3] for line in text.splitlines() if line.strip()]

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
