"""Running experiment episodes through the stack, on this machine or on a Ray cluster.

The episodes that differ only in their seed (same method, task, disturbance, protocol, A, T and
method variant) form a group; each group runs through one ``scripts/run_stack.py --seeds ... --json``
call - one set of node processes in serve mode on its own private ROS domain, one JSON line per
episode. Every episode is recorded to ``<out>/logs/<key>.mcap``; its ē is recomputed from the log
with the analysis code (:func:`t2s_tools.bag.reader.episode_from_log`) and stored in
``<out>/episodes/<key>.json`` with its provenance (:mod:`t2s_tools.experiments.provenance`). A
rerun skips episodes whose log and current result exist (``force`` redoes them; a stale one, made
by other source or configuration, runs again); only the missing seeds go into a group. An
episode that a group run lost or failed is retried once on its own (a single-episode
``run_stack.py --seed``) and otherwise reported and shown as incomplete in its cell - never
dropped from a mean.

Where the groups run is the backend (:func:`t2s_tools.experiments.dispatch.run_specs` chooses):
:func:`run_local` (``jobs`` groups at a time on this machine) or
:func:`t2s_tools.experiments.cluster.run_ray` (one Ray task per group, on whichever node Ray
picks). Both call :func:`run_group` on the node that runs the episodes, with the same
:class:`RunSettings`, so they give the same numbers.
"""
from __future__ import annotations

import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping

from t2s_common.core.methods import METHODS_FILE_ENV
from t2s_sim.sim_base import SimConfig
from t2s_tools.bag.metrics import SAFETY_COUNTS
from t2s_tools.bag.reader import episode_from_log
from t2s_tools.experiments import provenance
from t2s_tools.experiments.tables import EpisodeSpec
from t2s_tools.stack.processes import SCRIPTS

#: Control rate of the stack (Hz, the simulator's default): a complete episode has
#: ``duration_s * CONTROL_RATE_HZ`` steps.
CONTROL_RATE_HZ = SimConfig.control_rate_hz
#: Variables that change the numbers (thread counts, kernel choice, see :mod:`t2s_tools.portable`):
#: a remote episode gets the driver's values (or their absence), not its worker's.
NUMERIC_ENV = ('OPENBLAS_CORETYPE', 'OPENBLAS_NUM_THREADS', 'MKL_CBWR', 'MKL_NUM_THREADS',
               'ATEN_CPU_CAPABILITY', 'ONEDNN_MAX_CPU_ISA', 'OMP_NUM_THREADS',
               'NPY_DISABLE_CPU_FEATURES')

Report = Callable[[EpisodeSpec, dict], None]


@dataclass(frozen=True)
class RunSettings:
    """How every episode of a run is run (the same on every node)."""

    timeout_s: float = 300.0
    """Wall-time limit of one episode (s); a group of n episodes gets n times that plus 120 s."""
    duration_s: float = 20.0
    """Episode length (simulated s)."""
    env: tuple[tuple[str, str | None], ...] = ()
    """(name, value) set in the run_stack child's environment; value ``None`` removes the name."""
    variants: Mapping[str, str] = field(default_factory=dict)
    """Method variant id -> text of the methods.yaml its episodes use (:attr:`EpisodeSpec.variant`)."""
    plant: str = 'planar'
    """The plant every episode flies (``run_stack.py --plant``, passed through)."""

    @property
    def steps(self) -> int:
        """Control steps of a complete episode."""
        return int(round(self.duration_s * CONTROL_RATE_HZ))

    def provenance(self, spec: EpisodeSpec) -> dict[str, str]:
        """Commit, source and configuration hashes of ``spec`` run by this checkout
        (:mod:`t2s_tools.experiments.provenance`).
        """
        return provenance.stamp(spec, self.plant, self.duration_s, self.env,
                                self.variants.get(spec.variant, ''))


def driver_env() -> tuple[tuple[str, str | None], ...]:
    """This process's values of :data:`NUMERIC_ENV` (``None``: unset), for :attr:`RunSettings.env`."""
    return tuple((name, os.environ.get(name)) for name in NUMERIC_ENV)


def paths(out: Path, spec: EpisodeSpec) -> tuple[Path, Path]:
    """(MCAP log, result JSON) of an episode."""
    return out / 'logs' / f'{spec.key}.mcap', out / 'episodes' / f'{spec.key}.json'


def stored_result(out: Path, spec: EpisodeSpec, settings: RunSettings, force: bool = False) -> dict | None:
    """The stored result of a finished episode - a complete result of this length, made by this
    source and configuration - marked ``skipped`` (``None`` if there is none, or with ``force``).
    Its log need not exist: the logs stay on the machine that flew them (``results/logs`` is not
    committed), the result files are the record.
    """
    res_path = paths(out, spec)[1]
    if force or not res_path.exists():
        return None
    try:
        stored = json.loads(res_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not stored.get('ok', True) or stored.get('steps', settings.steps) != settings.steps:
        return None
    if provenance.stale_reason(stored, settings.provenance(spec)):
        return None   # made by other code or another configuration: run again
    return {**stored, 'skipped': True}


def host_info() -> dict:
    """Where this process runs: host name and pid, and the Ray node, task and worker if inside a
    Ray task.
    """
    info: dict[str, object] = {'hostname': socket.gethostname(), 'pid': os.getpid()}
    if 'ray' in sys.modules:
        import ray  # optional (requirements-ray.txt); only if this process uses it already

        if ray.is_initialized():
            ctx = ray.get_runtime_context()
            info.update(ray_node_id=ctx.get_node_id(), ray_task_id=ctx.get_task_id(),
                        ray_worker_id=ctx.get_worker_id())
    return info


def episode_result(spec: EpisodeSpec, summary: dict, log: Path, attempt: int,
                   steps: int = 1000) -> dict:
    """The result dict of a run_stack summary line, ē recomputed from the log; ``ok`` if the log
    has all ``steps`` steps.
    """
    episode = episode_from_log(log)
    reason = summary.get('reason', '')
    crashed = reason in episode.plant.crash_reasons
    return {'key': spec.key, 'table': spec.table, 'protocol': spec.protocol,
            'method': spec.method, 'variant': spec.variant, 'task': spec.condition.task,
            'disturbance': spec.condition.disturbance,
            'amplitude': spec.condition.amplitude, 'period_s': spec.condition.period_s,
            'seed': spec.seed, 'mean_error': episode.mean_error,
            'steps': episode.n_steps, 'run_stack_mean_error': summary['mean_error'],
            'fast_updates': summary['fast_updates'],
            'slow_updates': summary['slow_updates'], 'wall_s': summary['wall_s'],
            'domain_id': summary.get('domain_id'), 'host': host_info(),
            # a crash is a result: its figures up to the crash, counted as crashed
            'attempts': attempt, 'ok': episode.n_steps == steps or crashed,
            'reason': reason, 'crashed': crashed,
            'thrust_rate_rms': _finite_or_none(episode.thrust_rate_rms),
            # the 3D tables' figures: plant and mode of the episode, its time-mean attitude error
            # (from the log) and the simulator's deadline misses (None where it reports none)
            'plant': spec.plant, 'mode': spec.mode, 'fallback_enabled': spec.fallback,
            'mean_attitude_error_rad': _finite_or_none(episode.mean_attitude_error),
            'deadline_misses': summary.get('sim_deadline_misses'),
            # the controller's safety counts (None: a controller that did not report them)
            **{key: summary.get(key) for key in SAFETY_COUNTS}}


def _finite_or_none(value: float) -> float | None:
    """``value`` as a float, or None if it is not finite (stored as JSON null)."""
    return float(value) if math.isfinite(value) else None


def child_env(spec: EpisodeSpec, out: Path, settings: RunSettings) -> dict[str, str]:
    """Environment of the run_stack call of ``spec``'s group.

    Discovery stays on this host (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, no static peers);
    run_stack takes a domain id no other stack on this host uses
    (:func:`t2s_tools.stack.processes.private_domain`). :attr:`RunSettings.env` is applied; a method
    variant's methods.yaml is written to ``<out>/variants/<id>.yaml`` and named by
    :data:`METHODS_FILE_ENV`.
    """
    env = dict(os.environ)
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env['PYTHONUNBUFFERED'] = '1'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_STATIC_PEERS'] = ''
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.pop('RAY_AUTH_TOKEN', None)  # the cluster's secret stays out of the episode's processes
    for name, value in settings.env:
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    env.pop(METHODS_FILE_ENV, None)
    if spec.variant:
        path = out / 'variants' / f'{spec.variant}.yaml'
        path.parent.mkdir(parents=True, exist_ok=True)
        text = settings.variants[spec.variant]
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
        env[METHODS_FILE_ENV] = str(path.resolve())
    return env


def _die_with_parent() -> None:
    """In a child before exec: the default handling of SIGINT and SIGTERM, no blocked signals (a
    Ray worker ignores SIGINT, and an ignored signal stays ignored across exec: run_stack could not
    stop its nodes), and SIGTERM when its parent dies (Linux), so a killed runner or Ray worker
    takes its run_stack - which then stops its nodes - with it.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run_stack_cmd(spec: EpisodeSpec, settings: RunSettings, record: Path, log_dir: Path,
                   seeds: list[int] | None = None) -> list[str]:
    args = spec.run_stack_args()
    if seeds is not None:
        i = args.index('--seed')
        args[i:i + 2] = ['--seeds', ','.join(str(s) for s in seeds)]
    return [sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--plant', settings.plant,
            '--duration', repr(float(settings.duration_s)), '--json', '--record', str(record),
            '--log-dir', str(log_dir), '--timeout', str(settings.timeout_s)]


def run_episode(spec: EpisodeSpec, out: Path, force: bool, settings: RunSettings,
                attempts: tuple[int, ...] = (1, 2)) -> dict:
    """Run (or reuse) one episode on its own node processes, trying ``attempts``; returns its
    result dict (``ok`` False on failure).
    """
    reused = stored_result(out, spec, settings, force)
    if reused is not None:
        return reused
    log, res_path = paths(out, spec)
    res_path.parent.mkdir(parents=True, exist_ok=True)
    error = ''
    for attempt in attempts:
        cmd = _run_stack_cmd(spec, settings, log, out / 'node_logs' / spec.key)
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, env=child_env(spec, out, settings),
                                  timeout=settings.timeout_s + 60, preexec_fn=_die_with_parent)
        except subprocess.TimeoutExpired as exc:
            error = f'run_stack.py did not end within {exc.timeout} s'
            continue
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('{')]
        if proc.returncode == 0 and lines:
            result = {**episode_result(spec, json.loads(lines[-1]), log, attempt, settings.steps),
                      **settings.provenance(spec)}
            if result['ok']:
                res_path.write_text(json.dumps(result, indent=1))
                return result
            error = f'{result["steps"]} steps in the log'
        else:
            error = (proc.stderr or proc.stdout)[-2000:]
    return {'key': spec.key, 'ok': False, 'error': error, 'mean_error': float('nan'),
            'host': host_info()}


def groups(specs: Iterable[EpisodeSpec], max_size: int = 0) -> list[list[EpisodeSpec]]:
    """``specs`` grouped by everything but the seed (first-seen order; seeds ascending); with
    ``max_size`` > 0 a larger group is cut into consecutive chunks of at most that many episodes.
    """
    by: dict[tuple, list[EpisodeSpec]] = {}
    for spec in specs:
        by.setdefault(spec.group, []).append(spec)
    out = []
    for group in by.values():
        group = sorted(group, key=lambda s: s.seed)
        size = max_size if max_size > 0 else len(group)
        out += [group[i:i + size] for i in range(0, len(group), size)]
    return out


def stream_lines(cmd: list[str], stderr_path: Path, timeout_s: float, env: dict[str, str] | None = None):
    """Run ``cmd``, yield its stdout lines as they come; kill it after ``timeout_s``.

    Returns (as the generator's value) the exit status and the tail of its stderr.
    """
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    with open(stderr_path, 'w') as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env,
                                preexec_fn=_die_with_parent)
        timer = threading.Timer(timeout_s, proc.kill)
        timer.start()
        try:
            for line in proc.stdout:
                yield line
            proc.wait()
        finally:
            timer.cancel()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return proc.returncode, stderr_path.read_text(errors='replace')[-2000:]


def run_group(specs: list[EpisodeSpec], out: Path, force: bool, settings: RunSettings, report: Report,
              stream=stream_lines, single=run_episode) -> None:
    """Run the episodes of one group (same :attr:`EpisodeSpec.group`) through one
    ``run_stack.py --seeds`` call; ``report(spec, result)`` once per episode as its line arrives.

    Episodes with a stored result are reported as skipped and not run; an episode the group run
    lost (no line, a failed line, an incomplete log, the run died) is retried once on its own with
    ``single`` (attempt 2) - never dropped.
    """
    pending = []
    for spec in specs:
        reused = stored_result(out, spec, settings, force)
        if reused is not None:
            report(spec, reused)
        else:
            pending.append(spec)
    if len(pending) <= 1:  # nothing to share: the single-episode path
        for spec in pending:
            report(spec, single(spec, out, True, settings))
        return
    first = pending[0]
    by_seed = {s.seed: s for s in pending}
    name = first.key_template.format(seed=f'{pending[0].seed}-{pending[-1].seed}')
    cmd = _run_stack_cmd(first, settings, out / 'logs' / f'{first.key_template}.mcap',
                         out / 'node_logs' / name, seeds=list(by_seed))
    (out / 'episodes').mkdir(parents=True, exist_ok=True)
    errors: dict[int, str] = {}
    lines = stream(cmd, out / 'node_logs' / name / 'run_stack.stderr',
                   settings.timeout_s * len(pending) + 120, env=child_env(first, out, settings))
    try:
        while True:
            line = next(lines)
            if not line.startswith('{'):
                continue
            summary = json.loads(line)
            spec = by_seed.pop(summary.get('seed'), None)
            if spec is None:
                continue
            result = None
            if summary.get('reason') != 'batch_failed':
                log, res_path = paths(out, spec)
                try:
                    result = {**episode_result(spec, summary, log, 1, settings.steps),
                              **settings.provenance(spec)}
                except Exception as exc:  # noqa: BLE001 - an unreadable log: retried below
                    errors[spec.seed] = f'log unreadable: {exc!r}'
                else:
                    if result['ok']:
                        res_path.write_text(json.dumps(result, indent=1))
                        report(spec, result)
                        continue
                    errors[spec.seed] = f'{result["steps"]} steps in the log'
            else:
                errors[spec.seed] = summary.get('error', 'batch failed')
            by_seed[spec.seed] = spec  # retried below
    except StopIteration as stop:
        status, tail = stop.value or (None, '')
        if by_seed and status not in (None, 0):
            for seed in by_seed:
                errors.setdefault(seed, f'group run exited {status}: {tail}')
    except Exception as exc:  # noqa: BLE001 - the group run itself failed: retry its episodes
        for seed in by_seed:
            errors.setdefault(seed, f'group run failed: {exc!r}')
    for spec in sorted(by_seed.values(), key=lambda s: s.seed):
        result = single(spec, out, True, settings, attempts=(2,))
        if not result.get('ok'):
            result['error'] = (f'in the group run: {errors.get(spec.seed, "no summary line")}; '
                               f'retried alone: {result.get("error", "")}')
        report(spec, result)


def failure(spec: EpisodeSpec, error: str) -> dict:
    """The result of an episode that could not be run (reported, shown incomplete in its cell)."""
    return {'key': spec.key, 'ok': False, 'error': error, 'mean_error': float('nan')}


class Progress:
    """A progress line with an ETA on stderr (``report`` is thread-safe); collects the results."""

    def __init__(self, total: int, stream=None) -> None:
        self.total = max(1, total)
        self.stream = stream if stream is not None else sys.stderr
        self.results: dict[str, dict] = {}
        self.failed: list[dict] = []
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._ran = 0      # episodes run (not skipped): the ETA's rate
        self._ran_s = 0.0

    def report(self, spec: EpisodeSpec, res: dict) -> None:
        """Record ``res`` for ``spec`` and print the progress line."""
        with self._lock:
            self.results[spec.key] = res
            if not res.get('ok'):
                self.failed.append(res)
            done = len(self.results)
            elapsed = time.monotonic() - self._t0
            if not res.get('skipped'):
                self._ran += 1
                self._ran_s = elapsed
            eta = self._ran_s / self._ran * (self.total - done) if self._ran else math.nan
            bar = '#' * int(30 * done / self.total)
            status = 'skip' if res.get('skipped') else ('ok' if res.get('ok') else 'FAILED')
            where = res.get('host', {}).get('hostname', '')
            print(f'[{bar:<30}] {done}/{self.total} ETA {eta / 60:5.1f} min  {spec.key} {status} '
                  f'ē={res.get("mean_error", float("nan")):.4f} {where}',
                  file=self.stream, flush=True)

    @property
    def elapsed_s(self) -> float:
        """Wall time since the start (s)."""
        return time.monotonic() - self._t0


def pending_groups(specs: Iterable[EpisodeSpec], out: Path, force: bool, settings: RunSettings,
                   report: Report, max_size: int = 0) -> list[list[EpisodeSpec]]:
    """The groups of ``specs`` without their finished episodes (those are reported as skipped)."""
    todo = []
    for spec in specs:
        reused = stored_result(out, spec, settings, force)
        if reused is not None:
            report(spec, reused)
        else:
            todo.append(spec)
    return groups(todo, max_size)


def run_local(group_list: list[list[EpisodeSpec]], out: Path, settings: RunSettings, report: Report,
              jobs: int = 1) -> None:
    """Run the groups on this machine, ``jobs`` at a time."""
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {pool.submit(run_group, g, out, True, settings, report): g for g in group_list}
        for fut in as_completed(futures):
            try:
                fut.result()
            except Exception as exc:  # noqa: BLE001 - reported, never dropped silently
                for spec in futures[fut]:
                    report(spec, failure(spec, repr(exc)))


@dataclass(frozen=True)
class Backend:
    """Where the episodes run: ``local`` (``jobs`` groups at a time) or ``ray``."""

    name: str = 'local'
    jobs: int = 1
    address: str | None = None
    """Ray: the cluster to join (``auto``, ``HOST:PORT``); ``None`` starts a Ray instance here."""
    cpus_per_episode: float = 1.0
    """Ray: CPUs each task asks for."""
    logs: str = 'return'
    """Ray: ``return`` (logs come back to the driver as bytes) or ``shared`` (``out`` is a path
    every node shares; the nodes write into it)."""
    max_group: int = 0
    """Episodes per group at most (0: all seeds of a configuration in one group)."""
