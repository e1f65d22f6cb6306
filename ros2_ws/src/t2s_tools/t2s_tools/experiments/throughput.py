"""Episodes per minute of run_experiment.py on each backend, to size a cluster (scripts/bench_cluster.py).

Runs the same episodes (default: Table 1 under the scaled protocol, one seed: 12 single-episode
groups of 20 s episodes) with ``--backend local --jobs 1`` and ``--jobs 2``, and with
``--backend ray`` on a :class:`~t2s_tools.experiments.local_cluster.LocalCluster` of one node and
of two nodes (one CPU each), each into a fresh ``--out``. Reports the wall time, episodes per
minute and per minute per core, and the per-group cost of Ray over local (Ray, one node of one
CPU, against ``--jobs 1``: the same one-at-a-time schedule). Also the round trip of an empty Ray
task, the floor of that cost.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from t2s_tools.experiments.local_cluster import LocalCluster
from t2s_tools.stack.processes import REPO_ROOT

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
