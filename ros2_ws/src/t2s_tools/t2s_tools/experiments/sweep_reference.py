"""The episodes of a sweep (:mod:`t2s_tools.experiments.sweep`) through the ROS-free reference loop.

:func:`reference_episode` flies one episode as the stack would (on the plant's estimator where the
stack has one) and returns the sweep's result dict; :func:`run_reference` runs them on a backend
and, given an output directory, stores each result as it finishes (``<out>/reference/<key>.json``,
stamped with its provenance, :mod:`t2s_tools.experiments.provenance`) and reuses the stored results
of this source and configuration, so a sweep cut off resumes where it stopped.
"""
from __future__ import annotations

import json
import math
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_controller.safety import SafetyConfig
from t2s_tools.experiments import provenance, screen
from t2s_tools.experiments.cluster import run_tasks
from t2s_tools.experiments.reference_loop import protocol_sim_config, run_episode
from t2s_tools.experiments.runner import Backend, Progress, driver_env, failure, host_info
from t2s_tools.experiments.tables import EpisodeSpec


def reference_episode(spec: EpisodeSpec, overrides: dict, duration_s: float,
                      estimator_overrides: dict | None = None) -> dict:
    """One reference-loop episode of ``spec`` (its method, for its plant, with ``overrides``; its
    estimator with ``estimator_overrides``); its result dict (an episode alone,
    :attr:`EpisodeSpec.fallback` False, with the controller's nominal fallback disabled).
    """
    method = load_method(spec.method, overrides or None, plant=spec.plant)
    plant = get_plant(spec.plant)
    disturbance = plant.disturbance_config(spec.condition.disturbance, spec.protocol)
    # as the stack flies it: on the plant's default estimator (run_stack.py's --estimator), or
    # the plant's estimator for a method that holds its estimate (dob)
    on_estimator = screen.flies_on_estimator(plant, method)
    if estimator_overrides and not on_estimator:
        raise ValueError(f'{spec.method} flies without an estimator on {plant.name}')
    estimator = screen.estimator_for(plant, protocol_sim_config(plant, duration_s).control_dt_s,
                                     estimator_overrides) if on_estimator else None
    result = run_episode(method, spec.condition.task, disturbance, spec.seed,
                         duration_s=duration_s, plant=spec.plant, estimator=estimator,
                         safety=SafetyConfig(fallback=spec.fallback))
    attitude = result.mean_attitude_error_rad
    return {'key': spec.key, 'method': spec.method, 'variant': spec.variant, 'plant': spec.plant,
            'condition': f'{spec.condition.task}/{spec.condition.disturbance}',
            'protocol': spec.protocol, 'seed': spec.seed, 'fallback_enabled': spec.fallback,
            'mean_error': result.mean_error,
            'mean_attitude_error_rad': attitude if math.isfinite(attitude) else None,
            'updates': result.updates, 'steps': len(result.commands), 'wall_s': result.wall_s,
            'reason': result.reason, 'gate_refusals': result.gate_refusals,
            'fallbacks': result.fallbacks, 'fallback_steps': result.fallback_steps,
            'degradations': result.degradations, 'failed_solves': result.failed_solves,
            'thrust_rate_rms': rate if math.isfinite(rate := result.thrust_rate_rms) else None,
            'host': host_info(), 'ok': math.isfinite(result.mean_error)}


def _reference_job(job: tuple) -> dict:
    spec, overrides, duration_s, estimator = job
    try:
        return reference_episode(spec, overrides, duration_s, estimator)
    except Exception as exc:  # noqa: BLE001 - reported as a failed episode
        return failure(spec, repr(exc))


def reference_path(out: Path, spec: EpisodeSpec) -> Path:
    """Where the reference loop stores the result of ``spec``."""
    return out / 'reference' / f'{spec.key}.json'


def reference_stamp(spec: EpisodeSpec, overrides: dict, estimator: dict, duration_s: float) -> dict:
    """The provenance of a reference-loop episode of this checkout (:mod:`provenance`)."""
    text = json.dumps({'through': 'reference', 'method': overrides, 'estimator': estimator},
                      sort_keys=True)
    return provenance.stamp(spec, spec.plant, duration_s, driver_env(), text)


def run_reference(specs: list[EpisodeSpec], overrides: dict[str, tuple[dict, dict]],
                  duration_s: float, backend: Backend, progress: Progress,
                  out: Path | None = None, force: bool = False) -> None:
    """Run the reference-loop episodes (``overrides``: variant id -> (method overrides, estimator
    overrides)) on ``backend``; with ``out``, store each result as it comes and reuse the stored
    ones of this checkout (unless ``force``).
    """
    jobs, stamps = [], {}
    for s in specs:
        over, est = overrides.get(s.variant, ({}, {}))
        stamps[s.key] = reference_stamp(s, over, est, duration_s) if out is not None else {}
        stored = None if out is None or force else _stored(reference_path(out, s), stamps[s.key])
        if stored is not None:
            progress.report(s, stored)
        else:
            jobs.append((s, over, duration_s, est))

    def report(spec: EpisodeSpec, res: dict) -> None:
        res = {**res, **stamps[spec.key]}
        if out is not None:
            path = reference_path(out, spec)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f'.{os.getpid()}.tmp')
            tmp.write_text(json.dumps(res))
            tmp.replace(path)     # a run cut off never leaves half a file
        progress.report(spec, res)

    if backend.name == 'ray':
        run_tasks(_reference_job, [(job[0], (job,)) for job in jobs], backend.address,
                  backend.cpus_per_episode, report,
                  lambda spec, exc: report(spec, failure(spec, f'Ray task failed: {exc!r}')))
    elif backend.jobs <= 1:
        for job in jobs:
            report(job[0], _reference_job(job))
    else:
        with ProcessPoolExecutor(max_workers=backend.jobs) as pool:
            futures = {pool.submit(_reference_job, job): job[0] for job in jobs}
            for fut in as_completed(futures):
                report(futures[fut], fut.result())


def _stored(path: Path, stamp: dict) -> dict | None:
    """The stored result at ``path`` if it is complete and of ``stamp``, marked ``skipped``."""
    try:
        stored = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not stored.get('ok') or provenance.stale_reason(stored, stamp):
        return None
    return {**stored, 'skipped': True}
