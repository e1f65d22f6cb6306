#!/usr/bin/env python3
r"""Try a learner configuration quickly: ROS-free reference-loop episodes, ē per condition.

The reference loop (:func:`t2s_tools.experiments.reference_loop.run_episode`) runs the same cores as the three
nodes and gives the same ē as a lockstep run of the stack, in about a second per episode instead
of ten. This is how docs/learning_investigation.md compared schedules; it is a screening tool: the
tables themselves come from ``run_experiment.py`` through the stack.

    python scripts/sweep_reference.py --methods t2s neural --seeds 42 43 44
    python scripts/sweep_reference.py --methods t2s --set schedules.fast.every_steps=10 \
        --set schedules.fast.iterations=10 --set schedules.slow.recent_fraction=0  # SPEC schedule

``--set KEY=VALUE`` is a dotted method override (:func:`t2s_common.core.methods.load_method`; the
value is parsed as YAML) applied to every method that has that key; a method without it (e.g. a
'fast' schedule override on neural) runs unchanged and is marked so in the output.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

DEFAULT_CONDITIONS = ('stabilization/linear', 'stabilization/periodic', 'stabilization/payload',
                      'circle/linear', 'stabilization/linear_step', 'stabilization/polynomial')


def parse_set(items: list[str]) -> dict[str, object]:
    """``['a.b=1', 'c=[1, 2]']`` -> ``{'a.b': 1, 'c': [1, 2]}`` (values parsed as YAML)."""
    import yaml

    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--set needs KEY=VALUE, got {item!r}')
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):          # YAML 1.1 reads '1e-3' as a string
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        out[key.strip()] = parsed
    return out


def _method(name: str, overrides: dict[str, object]):
    """The method with the overrides it accepts, and whether any were dropped."""
    from t2s_common.core.methods import load_method

    try:
        return load_method(name, overrides or None), False
    except ValueError:
        if not overrides:
            raise
    kept = {}
    for key, value in overrides.items():   # keep the overrides this method has
        try:
            load_method(name, {key: value})
        except ValueError as exc:
            if 'has no schedule' in str(exc) or 'unknown' in str(exc):
                continue                   # not a key of this method
            raise                          # a key it has, with an invalid value
        kept[key] = value
    return load_method(name, kept or None), True


def run_one(job: tuple[str, dict, str, str, int, str, float]) -> dict:
    """One reference-loop episode; returns its row."""
    name, overrides, task, disturbance, seed, protocol, duration_s = job
    from t2s_common.core.disturbance import make_disturbance_config
    from t2s_tools.experiments.reference_loop import run_episode

    method, partial = _method(name, overrides)
    result = run_episode(method, task, make_disturbance_config(disturbance, protocol), seed,
                         duration_s=duration_s)
    return {'method': name, 'partial_overrides': partial, 'condition': f'{task}/{disturbance}',
            'protocol': protocol, 'seed': seed, 'mean_error': result.mean_error,
            'updates': result.updates}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--methods', nargs='+', default=['t2s'])
    ap.add_argument('--conditions', nargs='+', default=list(DEFAULT_CONDITIONS),
                    help='task/disturbance pairs')
    ap.add_argument('--seeds', nargs='+', type=int, default=[42, 43, 44])
    ap.add_argument('--protocol', choices=('scaled', 'paper'), default='scaled')
    ap.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE')
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--duration', type=float, default=20.0, help='episode length (s)')
    ap.add_argument('--json', action='store_true', help='print one JSON line per episode too')
    args = ap.parse_args(argv)
    try:
        overrides = parse_set(args.overrides)
        for name in args.methods:
            _method(name, overrides)
        conditions = [tuple(c.split('/')) for c in args.conditions]
        if any(len(c) != 2 for c in conditions):
            raise ValueError(f'conditions must be task/disturbance, got {args.conditions}')
    except ValueError as exc:
        print(f'sweep_reference.py: {exc}', file=sys.stderr)
        return 2
    jobs = [(m, overrides, t, d, s, args.protocol, args.duration) for m in args.methods for t, d in conditions
            for s in args.seeds]
    if args.jobs <= 1:
        rows = [run_one(job) for job in jobs]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(run_one, jobs))
    if args.json:
        for row in rows:
            print(json.dumps(row))
    width = max(len(c) for c in args.conditions)
    print(f"{'method':16s} {'condition':{width}s}  mean ē    per seed ({' '.join(map(str, args.seeds))})")
    for name in args.methods:
        for cond in args.conditions:
            es = [r['mean_error'] for r in rows if r['method'] == name and r['condition'] == cond]
            mark = ' (overrides partly n/a)' if any(r['partial_overrides'] for r in rows
                                                    if r['method'] == name) else ''
            print(f'{name:16s} {cond:{width}s}  {sum(es) / len(es):.5f}  '
                  + ' '.join(f'{e:.5f}' for e in es) + mark)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
