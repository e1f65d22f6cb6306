"""Running a set of experiment episodes on the chosen backend: this machine
(:func:`t2s_tools.experiments.runner.run_local`) or a Ray cluster
(:func:`t2s_tools.experiments.cluster.run_ray`).

The episodes already finished are reported as skipped, the rest are grouped (:func:`runner.groups
<t2s_tools.experiments.runner.groups>`) and handed to the backend; an episode no backend reported
is reported as failed, never dropped.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

from t2s_tools.experiments.cluster import run_ray
from t2s_tools.experiments.runner import Backend, Progress, RunSettings, failure, pending_groups, run_local
from t2s_tools.experiments.tables import EpisodeSpec


def run_specs(specs: Iterable[EpisodeSpec], out: Path, settings: RunSettings, backend: Backend,
              force: bool = False, progress: Progress | None = None) -> Progress:
    """Run (or reuse) every episode of ``specs`` (duplicate keys run once) on ``backend``;
    returns the :class:`Progress` holding every result, keyed by :attr:`EpisodeSpec.key`.
    """
    unique: dict[str, EpisodeSpec] = {}
    for spec in specs:
        unique.setdefault(spec.key, spec)
    progress = progress or Progress(len(unique))
    todo = pending_groups(unique.values(), out, force, settings, progress.report, backend.max_group)
    if backend.name == 'local':
        run_local(todo, out, settings, progress.report, backend.jobs)
    elif backend.name == 'ray':
        run_ray(todo, out, settings, progress.report, backend)
    else:
        raise ValueError(f'unknown backend {backend.name!r}; expected local or ray')
    for spec in unique.values():  # nothing is dropped: a backend that lost one reports it here
        if spec.key not in progress.results:
            progress.report(spec, failure(spec, 'no result came back'))
    return progress
