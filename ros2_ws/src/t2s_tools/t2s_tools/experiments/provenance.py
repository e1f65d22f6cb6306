"""Where a stored episode came from, and whether it is still this checkout's result.

Each episode file records the commit it was run at, a hash of the source that flew it and of its
configuration. The source is every ``.py``, ``.yaml`` and ``.xml`` under ``ros2_ws/src`` (the
nodes, their parameter files, the methods, the plants, the simulator's effects, the recorder and
the metrics read from the log, the runner that stores the episode) and the scripts a table run
starts (:data:`FLYING_SCRIPTS`), except what only reads stored episodes (:data:`NOT_FLYING`: the
claims, the Markdown, the figures, the sweep and the benches' helpers), so that a change of how a
table is shown or checked does not make its episodes stale. The configuration hash covers the
run_stack arguments without file paths, the episode length, the numeric environment and a method
variant's file. A stored episode whose source or configuration hash differs from this checkout's
is stale: the runner runs it again, and ``run_experiment.py --check`` lists it. The commit is
recorded for the reader, not compared: a change of the docs leaves results current.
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
#: The scripts of ``scripts/`` a table run starts: the experiment runner, the stack it calls and
#: every node process the stack starts (``t2s_tools.stack.runner``).
FLYING_SCRIPTS = ('run_experiment.py', 'run_stack.py', 'sim_node.py', 'estimator_node.py',
                  'controller_node.py', 'learner_node.py', 'composed.py', 'record.py',
                  'viz_node.py', 'live.py')
#: Files and folders under ``ros2_ws/src`` that read stored episodes but fly none.
NOT_FLYING = tuple(f'ros2_ws/src/t2s_tools/t2s_tools/{p}' for p in (
    'experiments/claims.py', 'experiments/table_markdown.py', 'experiments/methods_table.py',
    'experiments/paper_values.py', 'experiments/sweep.py', 'experiments/sweep_reference.py',
    'experiments/screen.py', 'experiments/conditioning.py', 'experiments/throughput.py',
    'figures'))


def source_files(root=REPO_ROOT) -> list:
    """The files :func:`source_hash` covers, sorted (paths under ``root``)."""
    out = []
    for top in SOURCE_DIRS:
        for path in sorted((root / top).rglob('*')):
            rel = path.relative_to(root).as_posix()
            if path.suffix not in SOURCE_SUFFIXES or not path.is_file() or any(
                    part == '__pycache__' or part.endswith('.egg-info') for part in path.parts):
                continue
            if top == 'scripts' and rel[len('scripts/'):] not in FLYING_SCRIPTS:
                continue
            if any(rel == n or rel.startswith(n + '/') for n in NOT_FLYING):
                continue
            out.append(path)
    return out


def _digest(root) -> str:
    digest = hashlib.sha256()
    for path in source_files(root):
        digest.update(path.relative_to(root).as_posix().encode() + b'\0')
        digest.update(path.read_bytes() + b'\0')
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 (hex, 16 digits) over the paths and contents of :func:`source_files`."""
    return _digest(REPO_ROOT)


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
