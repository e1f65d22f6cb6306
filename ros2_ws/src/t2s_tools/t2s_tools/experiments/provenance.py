"""Where a stored episode came from, and whether it is still this checkout's result.

Each episode file records the commit it was run at, a hash of the source of the packages and
scripts that flew it (every ``.py``, ``.yaml`` and ``.xml`` under ``ros2_ws/src`` and ``scripts``:
the nodes, their parameter files, the methods, the plants and the simulator's effects) and a hash
of its configuration (the run_stack arguments without file paths, the episode length, the numeric
environment, a method variant's file). A stored episode whose source or configuration hash differs
from this checkout's is stale: the runner runs it again, and ``run_experiment.py --check`` lists it.
The commit is recorded for the reader, not compared: a change of the docs leaves results current.
"""
from __future__ import annotations

import functools
import hashlib
import json
import subprocess

from t2s_tools.experiments.tables import EpisodeSpec
from t2s_tools.stack.processes import REPO_ROOT

#: What is hashed as the source that flies an episode (relative to the repository root).
SOURCE_DIRS = ('ros2_ws/src', 'scripts')
SOURCE_SUFFIXES = ('.py', '.yaml', '.xml')


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 (hex, 16 digits) over the paths and contents of the source files."""
    digest = hashlib.sha256()
    for top in SOURCE_DIRS:
        for path in sorted((REPO_ROOT / top).rglob('*')):
            if path.suffix not in SOURCE_SUFFIXES or not path.is_file() or any(
                    part == '__pycache__' or part.endswith('.egg-info') for part in path.parts):
                continue
            digest.update(str(path.relative_to(REPO_ROOT)).encode() + b'\0')
            digest.update(path.read_bytes() + b'\0')
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def commit() -> str:
    """The checkout's commit, ``+dirty`` if its source differs from it; ``unknown`` without git."""
    try:
        head = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no', '--',
                                *SOURCE_DIRS], cwd=REPO_ROOT, capture_output=True, text=True,
                               timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return 'unknown'
    return head + ('+dirty' if dirty else '')


def config_hash(spec: EpisodeSpec, plant: str, duration_s: float,
                env: tuple[tuple[str, str | None], ...], variant_text: str) -> str:
    """SHA-256 (hex, 16 digits) of what configures ``spec`` beyond the source."""
    doc = {'args': spec.run_stack_args(), 'plant': plant, 'duration_s': float(duration_s),
           'env': sorted((k, v) for k, v in env), 'variant': variant_text}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def stamp(spec: EpisodeSpec, plant: str, duration_s: float,
          env: tuple[tuple[str, str | None], ...], variant_text: str) -> dict[str, str]:
    """The provenance fields of an episode file made by this checkout."""
    return {'commit': commit(), 'source_hash': source_hash(),
            'config_hash': config_hash(spec, plant, duration_s, env, variant_text)}


def stale_reason(stored: dict, expected: dict[str, str]) -> str:
    """Why a stored result is not this checkout's (``expected``: :func:`stamp`), '' if it is."""
    if 'source_hash' not in stored or 'config_hash' not in stored:
        return 'no provenance recorded'
    if stored['source_hash'] != expected['source_hash']:
        return (f'made by other source (commit {stored.get("commit", "unknown")}, source '
                f'{stored["source_hash"]}; now {expected["source_hash"]})')
    if stored['config_hash'] != expected['config_hash']:
        return f'made with another configuration ({stored["config_hash"]}; now {expected["config_hash"]})'
    return ''
