"""Starting and stopping the stack's nodes as child processes on a private ROS domain.

Used by the episode runner (:mod:`t2s_tools.stack.runner`) and the tests. Nothing here imports
rclpy; the episode monitor that needs it lives in :mod:`t2s_tools.nodes.monitor`.
"""
from __future__ import annotations

import fcntl
import os
import random
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator

#: Repository root (scripts/ lives here) when running from a source checkout.
REPO_ROOT = Path(__file__).resolve().parents[5]
SCRIPTS = REPO_ROOT / 'scripts'
#: ROS domain ids handed out to private stacks (localhost-only discovery on top).
DOMAIN_RANGE = (1, 101)
_LOCK_DIR = Path(os.environ.get('T2S_DOMAIN_LOCK_DIR', '/tmp/t2s_domains'))


@contextmanager
def private_domain(domain_id: int | None = None) -> Iterator[int]:
    """Reserve a ROS domain id for this process (a lock file per id) for the ``with`` block; the
    shared-memory ports of the domain that no process owns are removed when it is taken.
    """
    _LOCK_DIR.mkdir(parents=True, exist_ok=True)
    candidates = [domain_id] if domain_id is not None else random.sample(
        range(DOMAIN_RANGE[0], DOMAIN_RANGE[1] + 1), DOMAIN_RANGE[1] - DOMAIN_RANGE[0] + 1)
    for cand in candidates:
        fh = open(_LOCK_DIR / f'{cand}.lock', 'w')  # noqa: SIM115 - held for the block
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            if domain_id is not None:  # asked for explicitly: share it (another tool joins)
                yield domain_id
                return
            continue
        # A port a killed participant of this domain left behind: Fast DDS would reset it as a
        # "zombie" (a warning) for the next participant to take that number; nobody owns it now.
        clean_stale_shm(SHM_DIR, min_age_s=0.0, domain_id=cand)
        try:
            yield cand
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()
        return
    raise RuntimeError('no free ROS domain id')


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment of a child process on ``domain_id`` with localhost-only discovery."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)
    # safety: UDP bound to the loopback interface (+ shared memory); docs/safety.md
    from t2s_common.ros.qos import PROFILES_ENV, profile_path  # imports rclpy: see the docstring
    env.setdefault(PROFILES_ENV, profile_path())
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return env


def ros_args(params: dict[str, object], params_file: Path | None = None) -> list[str]:
    """``--ros-args [--params-file F] -p name:=value ...`` for ``params``."""
    out = ['--ros-args']
    if params_file is not None:
        out += ['--params-file', str(params_file)]
    for name, value in params.items():
        out += ['-p', f'{name}:={_param_text(value)}']
    return out


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value) if value == value else '.nan'
    return str(value)


#: Where Fast DDS keeps its shared-memory segments and ports (``fastrtps_*``).
SHM_DIR = Path('/dev/shm')
#: RTPS port numbers (the shared-memory ports use them too): ``PORT_BASE + DOMAIN_GAIN * domain``
#: plus an offset below ``DOMAIN_GAIN`` for each of the domain's ports.
PORT_BASE = 7400
DOMAIN_GAIN = 250


def _port_number(name: str) -> int | None:
    """N of a port file ``fastrtps_port<N>`` (its ``_el`` lock file too); None for another file."""
    stem = name[len('fastrtps_port'):] if name.startswith('fastrtps_port') else ''
    stem = stem[:-3] if stem.endswith(('_el', '_sl')) else stem
    return int(stem) if stem.isdigit() else None


def in_domain(name: str, domain_id: int | None) -> bool:
    """Whether the file ``name`` may belong to a participant of ``domain_id`` (None: any domain):
    a port numbered in that domain's range, or a file numbered host-wide (a participant's segment,
    named by its GUID; the ports of Fast DDS's default shared-memory transport, from 7000).
    """
    n = _port_number(name)
    if domain_id is None or n is None or n < PORT_BASE:
        return True
    return 0 <= n - PORT_BASE - DOMAIN_GAIN * domain_id < DOMAIN_GAIN


def clean_stale_shm(shm_dir: Path = SHM_DIR, min_age_s: float = 5.0,
                    domain_id: int | None = None) -> list[str]:
    """Remove the Fast DDS shared-memory segments and ports no live process owns; returns their
    names.

    A process that ends normally removes its segment and its receiving port; one killed (SIGKILL,
    a crash) leaves both, and a port whose writers were killed outlives its owner. Such a port is
    harmful: a new participant that gets the same port number reopens it with the old settings
    and a dead listener that never frees a cell, and writers pin their buffers in it. The owner
    holds a lock file (``<name>_el``) for its lifetime, so a file whose lock file is missing or
    can be taken has no owner (what Fast DDS checks before it reuses a port); a port that readers
    share (``<name>_sl``) is left alone. A file younger than
    ``min_age_s`` may belong to a process that is creating it and is left for a later call.
    ``domain_id``: of the ports only that domain's (another stack's dead port is its own to
    clean once its writers have let go; a segment, named by its participant, is safe to remove).
    """
    removed = []
    now = time.time()
    for path in sorted(shm_dir.glob('fastrtps_*')):
        name = path.name
        if name.endswith('_el') or name.endswith('_sl') or not in_domain(name, domain_id):
            continue
        lock = shm_dir / f'{name}_el'
        if (shm_dir / f'{name}_sl').exists():   # a port shared by readers: not ours to judge
            continue
        try:
            if now - path.stat().st_mtime < min_age_s or \
                    (lock.exists() and now - lock.stat().st_mtime < min_age_s):
                continue
        except OSError:   # it went meanwhile
            continue
        fh = _free_lock(lock, create=True)   # creates a missing lock file (removed below)
        if fh is None:   # held: a live process owns it
            continue
        with fh:
            try:
                for stale in (path, shm_dir / f'sem.{name}_mutex', lock):
                    stale.unlink(missing_ok=True)
            except OSError:
                continue
        removed.append(name)
    return removed


def _free_lock(lock: Path, create: bool = False) -> BinaryIO | None:
    """``lock`` opened and locked by this process if no live process holds its lock (the
    caller closes the file to let it go), else None. ``create``: a missing lock file is made.
    """
    try:
        fh = open(lock, 'ab' if create else 'rb')  # noqa: SIM115 - the caller closes it
    except OSError:
        return None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


#: How long the port numbers of a participant that died stay reserved (s): the writers that had
#: its ports open find them dead only after the profile's ``healthy_check_timeout_ms`` (10 s,
#: t2s_common's ``config/fastdds_host_only.xml``).
PORT_RESERVE_S = 12.0


class DeadPorts:
    """Keeps the shared-memory port numbers of dead participants from being taken again while the
    writers that had those ports open still push into them.

    A participant receives on ``fastrtps_port<N>``, N given by its participant id, and a new
    participant takes the lowest N whose lock file (``<name>_el``) is free. A node restarted within
    seconds of a crash would take the dead node's N: the writers go on pushing into the dead port
    they have open, and once they find it dead they remove the name, by then the new node's port,
    and the new node stays deaf (docs/safety.md). :meth:`reserve` holds the lock of every
    port no live process owns for :data:`PORT_RESERVE_S`, so a node started meanwhile takes a
    fresh N; :func:`clean_stale_shm` leaves a held port alone.
    """

    def __init__(self, shm_dir: Path = SHM_DIR, hold_s: float = PORT_RESERVE_S,
                 domain_id: int | None = None) -> None:
        self.shm_dir = shm_dir
        self.hold_s = hold_s
        # Only this domain's ports (None: every domain's): another stack's dead port is that
        # stack's to hold, and a reservation here would keep it from being cleaned.
        self.domain_id = domain_id
        self._held: dict[str, tuple[float, Any]] = {}   # port name -> (until, open lock file)

    @property
    def held(self) -> list[str]:
        """Names of the ports reserved now."""
        return sorted(self._held)

    def reserve(self) -> list[str]:
        """Release the reservations that expired, then reserve every port without a live owner
        not reserved yet; returns the names reserved by this call.
        """
        now = time.monotonic()
        for name, (until, fh) in list(self._held.items()):
            if now >= until:
                fh.close()
                del self._held[name]
        reserved = []
        for lock in sorted(self.shm_dir.glob('fastrtps_port*_el')):
            name = lock.name[:-len('_el')]
            if name in self._held or not in_domain(name, self.domain_id) \
                    or (self.shm_dir / f'{name}_sl').exists():
                continue   # held already, another domain's, or a port that readers share
            fh = _free_lock(lock)   # kept open while reserved
            if fh is None:   # a live participant owns it
                continue
            self._held[name] = (now + self.hold_s, fh)
            reserved.append(name)
        return reserved

    def release(self) -> None:
        """Give every reserved port number back."""
        for _, fh in self._held.values():
            fh.close()
        self._held = {}


class NodeFailure(RuntimeError):
    """A node process died."""


@dataclass
class Child:
    """A node process started by :class:`Stack`."""

    name: str
    proc: subprocess.Popen
    log_path: Path

    def stacks_and_tail(self, lines: int = 60, wait_s: float = 2.0) -> str:
        """Ask a live child for its Python stacks (SIGUSR1: ``faulthandler``, registered by
        :func:`t2s_common.ros.node_main.run_node`, writes them to its log), then the log's tail.
        """
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGUSR1)
                time.sleep(wait_s)
            except OSError:
                pass
        return self.tail(lines) if self.log_path.exists() else '(no log)'

    def tail(self, lines: int = 20) -> str:
        """Last ``lines`` lines of its log ('' if there is none)."""
        if not self.log_path.exists():
            return ''
        return '\n'.join(self.log_path.read_text(errors='replace').splitlines()[-lines:])


def _reap(child: Child, timeout_s: float) -> None:
    """Wait up to ``timeout_s`` for ``child`` to exit, SIGKILL it if it has not."""
    try:
        child.proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.proc.kill()
        child.proc.wait()


@dataclass
class Stack:
    """The node processes of one run; stop them with :meth:`stop` (also on errors)."""

    domain_id: int
    log_dir: Path
    children: list[Child] = field(default_factory=list)
    dead_ports: DeadPorts | None = None
    """Port numbers of this domain's participants that died, kept from a node started soon after
    (default: a :class:`DeadPorts` of :attr:`domain_id`)."""
    _crashed_seen: set[int] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        if self.dead_ports is None:
            self.dead_ports = DeadPorts(domain_id=self.domain_id)

    def start(self, name: str, script: str, args: list[str], log_name: str | None = None) -> Child:
        """Start ``scripts/<script>`` with ``args``; stdout and stderr go to
        ``<log_dir>/<log_name or name>.log``.
        """
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.dead_ports.reserve()   # a dead node's port number: not for the new participant
        # a dead node's port would hold up the new participant (profile)
        clean_stale_shm(domain_id=self.domain_id)
        log_path = self.log_dir / f'{log_name or name}.log'
        with open(log_path, 'w') as log:
            proc = subprocess.Popen([sys.executable, str(SCRIPTS / script), *args],
                                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    env=ros_env(self.domain_id), start_new_session=True)
        child = Child(name, proc, log_path)
        self.children.append(child)
        return child

    def stop_child(self, child: Child, timeout_s: float = 15.0) -> int:
        """SIGINT one child, wait (SIGKILL after ``timeout_s``) and forget it; its exit status."""
        if child.proc.poll() is None:
            try:
                child.proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
        _reap(child, timeout_s)
        self.children.remove(child)
        return child.proc.returncode

    def dead(self) -> list[Child]:
        """Children that have exited (the port numbers of one that crashed are reserved)."""
        out = [c for c in self.children if c.proc.poll() is not None]
        crashed = {id(c) for c in out if c.proc.returncode != 0}
        if crashed - self._crashed_seen:
            self._crashed_seen |= crashed
            self.dead_ports.reserve()
        return out

    def stop(self, timeout_s: float = 15.0, last: tuple[str, ...] = ('recorder',)) -> dict[str, int]:
        """SIGINT every child (those named in ``last`` after the others), wait, SIGKILL stragglers.

        The children run in their own sessions, so a terminal's Ctrl-C reaches only this process:
        this is what stops them. A KeyboardInterrupt while stopping (a second Ctrl-C) does not cut
        it short: the stopping goes on and the interrupt is raised once every child is gone.

        Returns {name: exit status} (negative: killed by that signal).
        """
        groups = ([c for c in self.children if c.name not in last],
                  [c for c in self.children if c.name in last])
        signalled: dict[int, float] = {}  # id(child) -> wait deadline (monotonic s)
        interrupt: KeyboardInterrupt | None = None
        while True:
            try:
                for group in groups:
                    self._stop_group(group, signalled, timeout_s)
                break
            except KeyboardInterrupt as exc:
                interrupt = exc
        if interrupt is not None:
            raise interrupt
        codes = {c.name: c.proc.returncode for c in self.children}
        self.dead_ports.release()   # every node of the stack is gone, and every writer with it
        if any(code is not None and code < 0 for code in codes.values()):
            # a killed node leaves its segment and its port behind
            clean_stale_shm(domain_id=self.domain_id)
        return codes

    @staticmethod
    def _stop_group(group: list[Child], signalled: dict[int, float], timeout_s: float) -> None:
        """SIGINT the children of ``group`` not signalled yet, wait for all, SIGKILL stragglers."""
        for c in group:
            if id(c) not in signalled:
                signalled[id(c)] = time.monotonic() + timeout_s
                if c.proc.poll() is None:
                    try:
                        c.proc.send_signal(signal.SIGINT)
                    except ProcessLookupError:
                        pass
        for c in group:
            _reap(c, max(0.0, signalled[id(c)] - time.monotonic()))

    def tail(self, name: str, lines: int = 20) -> str:
        """Last ``lines`` lines of a child's log."""
        for c in self.children:
            if c.name == name and c.log_path.exists():
                return c.tail(lines)
        return ''
