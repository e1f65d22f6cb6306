"""Experiment episodes on a Ray cluster: one Ray task per group of episodes.

Each task runs :func:`t2s_tools.experiments.runner.run_group` on whichever node Ray picks, exactly
as a local run does: the real stack through ``scripts/run_stack.py`` of that node's checkout, in
lockstep, recorded, ē recomputed from the log, on a ROS domain no other stack on that host uses
and with discovery limited to the host. The task records into a scratch directory of its node
and, when the group is done, either returns the logs to the driver as bytes (``logs='return'``)
or moves them into ``out`` (``logs='shared'``: ``out`` is a path every node shares). Results
(with the Ray node, task and worker that ran them) return to the driver, which writes
``<out>/episodes/*.json`` and the tables.

A task asks for ``cpus_per_episode`` CPUs (a group's episodes run one after the other). A task
whose worker dies is run again once by Ray (``max_retries=1``); if that fails too its episodes
are reported as failed - never dropped from a mean. :func:`run_tasks` is the one Ray submit/wait
loop (the sweeps' reference-loop episodes use it too). Ray is imported here only: the local
backend needs no Ray.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable

from t2s_tools.experiments.runner import Backend, Report, RunSettings, failure, host_info, run_group
from t2s_tools.experiments.tables import EpisodeSpec

#: Where a task records its episodes on its node before they are returned or moved: under the
#: node's Ray temp directory (removed with the node's session), else under this.
SCRATCH_DIR = Path(tempfile.gettempdir()) / 't2s_ray_episodes'
#: What a task hands back: the logs and node logs (``logs='return'``).
RETURNED_DIRS = ('logs', 'node_logs')
#: Ray retries of a task whose worker died.
MAX_RETRIES = 1


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def scratch_base() -> Path:
    """The scratch directory of this node (see :data:`SCRATCH_DIR`)."""
    try:
        import ray  # optional: inside a Ray task it is there

        return Path(ray.get_runtime_context().get_temp_dir()) / 't2s_episodes'
    except Exception:  # noqa: BLE001 - outside a Ray task, or an older Ray
        return SCRATCH_DIR


def _clean_stale_scratch(base: Path) -> None:
    """Remove the scratch directories of tasks whose worker died (named ``<pid>-...``)."""
    for path in base.glob('*-*'):
        pid = path.name.split('-', 1)[0]
        if pid.isdigit() and not _pid_alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def _move(src: Path, dest: Path) -> None:
    """Move ``src`` to ``dest`` so that ``dest`` appears complete or not at all."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f'.{dest.name}.{os.getpid()}.part')
    shutil.copyfile(src, tmp)
    os.replace(tmp, dest)


def group_task(specs: list[EpisodeSpec], settings: RunSettings, logs: str,
               shared_out: str | None) -> dict:
    """Body of one Ray task: run the group in a scratch directory of this node.

    Returns ``{'results': [(key, result), ...], 'files': {relative path: bytes}, 'host': ...}``;
    ``files`` is empty with ``logs='shared'`` (they were moved into ``shared_out``).
    """
    base = scratch_base()
    base.mkdir(parents=True, exist_ok=True)
    _clean_stale_scratch(base)
    scratch = Path(tempfile.mkdtemp(prefix=f'{os.getpid()}-', dir=base))
    results: list[tuple[str, dict]] = []
    try:
        run_group(specs, scratch, True, settings, lambda spec, res: results.append((spec.key, res)))
        files: dict[str, bytes] = {}
        for sub in RETURNED_DIRS:
            for path in sorted((scratch / sub).rglob('*')):
                if not path.is_file():
                    continue
                rel = path.relative_to(scratch)
                if logs == 'shared':
                    _move(path, Path(shared_out) / rel)
                else:
                    files[str(rel)] = path.read_bytes()
        return {'results': results, 'files': files, 'host': host_info()}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _store(out: Path, reply: dict) -> None:
    """Driver side: write returned files, then the episodes' result JSON (log before result)."""
    for rel, data in reply['files'].items():
        dest = out / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(data)
    for key, res in reply['results']:
        if res.get('ok'):
            res_path = out / 'episodes' / f'{key}.json'
            res_path.parent.mkdir(parents=True, exist_ok=True)
            res_path.write_text(json.dumps(res, indent=1))


def run_tasks(body: Callable, jobs: Iterable[tuple[Any, tuple]], address: str | None,
              num_cpus: float, on_reply: Callable[[Any, Any], None],
              on_error: Callable[[Any, Exception], None]) -> None:
    """Run ``body(*args)`` as one Ray task per ``(key, args)`` of ``jobs`` on the cluster at
    ``address`` (``None``: a Ray instance started here, and stopped at the end); as each task ends,
    ``on_reply(key, reply)``, or ``on_error(key, exc)`` for a task that failed (tried
    :data:`MAX_RETRIES` + 1 times). Ctrl-C cancels the tasks not yet done.
    """
    import ray  # optional (requirements-ray.txt): only the Ray backend needs it

    started = not ray.is_initialized()
    if started:
        kwargs = {'include_dashboard': False} if address is None else {}
        ray.init(address=address, log_to_driver=False, **kwargs)
    try:
        task = ray.remote(body).options(num_cpus=num_cpus, max_retries=MAX_RETRIES,
                                        retry_exceptions=False)
        pending = {task.remote(*args): key for key, args in jobs}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    key = pending.pop(ref)
                    try:
                        reply = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - the task failed: reported
                        on_error(key, exc)
                        continue
                    on_reply(key, reply)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def run_ray(group_list: list[list[EpisodeSpec]], out: Path, settings: RunSettings, report: Report,
            backend: Backend) -> None:
    """Run each group as a Ray task on the cluster at ``backend.address``; ``report`` each
    episode as its task's reply arrives.
    """
    if backend.logs not in ('return', 'shared'):
        raise ValueError(f"logs must be 'return' or 'shared', got {backend.logs!r}")
    shared_out = str(out.resolve()) if backend.logs == 'shared' else None
    if shared_out is not None:
        out.mkdir(parents=True, exist_ok=True)

    def stored(group: list[EpisodeSpec], reply: dict) -> None:
        _store(out, reply)
        by_key = dict(reply['results'])
        for spec in group:
            res = by_key.get(spec.key) or {**failure(spec, 'the task returned no result'),
                                           'host': reply['host']}
            report(spec, res)

    def failed(group: list[EpisodeSpec], exc: Exception) -> None:
        for spec in group:
            report(spec, failure(spec, f'Ray task failed (tried {MAX_RETRIES + 1} '
                                       f'times): {exc!r}'[-2000:]))

    run_tasks(group_task, [(group, (group, settings, backend.logs, shared_out)) for group in group_list],
              backend.address, backend.cpus_per_episode, stored, failed)
