#!/usr/bin/env python3
"""Benchmark of the weight updates: the learner's fast and slow updates
and the latency from the learner publishing an update to the controller solving with it.

* (a), (b) Update cost: the learner core of ``--method`` (t2s) and ``--plant``
  (:func:`~t2s_learner.factory.make_learner`: stgp's is its GP's; torch, one thread, seed 42)
  replays the transitions of a real closed-loop episode on its schedule (planar: 200 fast and 40
  slow updates per replay; quad3d: 500 and 20) and each update's ``compute_ms`` (batch, Adam
  iterations, weight extraction; stgp: the GP's transition and the weights) is collected. The
  episode: the plant's simulator (seed 42, ``--task``, ``--disturbance``, its sensing effects as
  the simulator node sets them) flown by the nominal MPC in the reference loop
  (:class:`~t2s_tools.experiments.reference_loop.Episode`, no ROS); the states as the controller
  receives them and the commands as applied, paired for the measurement delay as the learner node
  pairs them.
* (c) Apply latency, from real runs of the three nodes (``run_stack.py --plant``, no recording): the
  learner's diagnostics carry ``publish_wall_ns`` (wall clock just before the weight message is
  published), the controller's carry ``applied`` and ``apply_wall_ns`` (wall clock when the first
  solve with that update has returned). Lockstep, and realtime mode for ``--realtime-duration`` s.

Last line with ``--json``: ``{"fast": {"median_ms", "p99_ms"}, "slow": {...},
"apply_latency": {"p99_ms", "median_ms", ..., "lockstep": {...}, "realtime": {...}}, "machine": {...}}``
(``apply_latency`` at the top level is the worse of the two modes).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402
from bench_stack import instrumented_run  # noqa: E402

from t2s_common.core.methods import load_method  # noqa: E402
from t2s_common.plants import PLANTS, get_plant  # noqa: E402
from t2s_controller.controller_node_params import PARAMS as CONTROLLER_PARAMS  # noqa: E402
from t2s_controller.factory import controller_from_params  # noqa: E402
from t2s_learner.factory import make_learner  # noqa: E402
from t2s_learner.learner import LearnerConfig  # noqa: E402
from t2s_sim.protocol import simulator_class  # noqa: E402
from t2s_sim.sim_base import SimConfig  # noqa: E402
from t2s_sim.sim_node import PARAMS as SIM_PARAMS  # noqa: E402
from t2s_sim.sim_node import resolve_params  # noqa: E402
from t2s_tools.experiments.reference_loop import Episode  # noqa: E402


def nominal_episode(plant_name: str, task: str, disturbance: str, seed: int,
                    duration_s: float = 20.0) -> tuple[list, float]:
    """Transitions of one nominal closed-loop episode of the plant's simulator, as the learner
    node would form them: ``([Transition, ...], dt_s)``.

    The simulator is built as the simulator node builds it (its parameter defaults, the plant's
    defaults resolved, every effect seeded from ``seed``); the controller as the controller node
    builds it (:func:`~t2s_controller.factory.controller_from_params`, method ``nominal``,
    compensating the simulator's measurement delay).
    """
    plant = get_plant(plant_name)
    p = {**{s.name: s.default for s in SIM_PARAMS}, 'plant': plant_name, 'task': task,
         'disturbance': disturbance, 'seed': seed, 'duration_s': duration_s}
    sim_p = resolve_params(p, plant)
    rng = np.random.default_rng(seed)
    x0 = plant.sample_initial_state(rng, task)
    config = SimConfig(physics_rate_hz=sim_p['physics_rate_hz'],
                       control_rate_hz=p['control_rate_hz'], duration_s=duration_s)
    sim = simulator_class(plant).from_node_params(sim_p, config, rng)
    sim.reset(x0)
    delay = int(sim.measurement_delay_steps)
    controller = controller_from_params({
        **{s.name: s.default for s in CONTROLLER_PARAMS}, 'plant': plant_name, 'method': 'nominal',
        'task': task, 'disturbance': 'none', 'measurement_delay_steps': delay,
        'control_rate_hz': p['control_rate_hz'], 'duration_s': duration_s})
    transitions = []
    with Episode(controller.plant, sim, controller, int(round(duration_s * p['control_rate_hz'])),
                 delay_steps=delay) as ep:
        for step in ep.steps():
            transitions.extend(step.transitions)
        dt_s = ep.dt_s
    return transitions, dt_s


def update_costs(method_name: str, seed: int, replays: int, plant_name: str = 'planar',
                 task: str = 'circle', disturbance: str = 'none') -> dict[str, list[float]]:
    """compute_ms of every update of ``replays`` replays of one episode (:func:`nominal_episode`)."""
    plant = get_plant(plant_name)
    method = load_method(method_name, plant=plant)
    transitions, dt_s = nominal_episode(plant_name, task, disturbance, seed)
    costs: dict[str, list[float]] = {'fast': [], 'slow': [], 'wall_fast': [], 'wall_slow': []}
    for _ in range(replays):
        learner = make_learner(LearnerConfig(method=method, dt_s=dt_s, seed=seed, torch_threads=1),
                               plant)
        for tr in transitions:
            i = learner.add_transition(tr.x, tr.u, tr.x_next, tr.t_s)
            t0 = time.perf_counter()
            updates = learner.update(i, step=tr.step)
            wall = (time.perf_counter() - t0) * 1e3
            for upd in updates:
                key = 'slow' if 'slow' in upd.schedule.sets else 'fast'
                costs[key].append(upd.compute_ms)
                if len(updates) == 1:  # the wall time of update() around this update alone
                    costs[f'wall_{key}'].append(wall)
    return costs


def apply_latencies(run: dict) -> list[float]:
    """publish -> applied latency (ms) of every update that the controller applied."""
    published = {}
    for d in run['learner']:
        if 'publish_wall_ns' in d:
            published[(d['set'], int(d['version']))] = int(d['publish_wall_ns'])
    out = []
    for d in run['mpc']:
        if 'apply_wall_ns' not in d:
            continue
        for item in filter(None, d.get('applied', '').split(',')):
            name, _, version = item.partition(':')
            key = (name, int(version))
            if key in published:
                out.append((int(d['apply_wall_ns']) - published[key]) * 1e-6)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--plant', default='planar', choices=PLANTS)
    ap.add_argument('--method', default='t2s')
    ap.add_argument('--task', default='circle', help='task of the replayed episode (a task of the plant)')
    ap.add_argument('--disturbance', default='none',
                    help='disturbance of the replayed episode (one of the plant\'s)')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--replays', type=int, default=2, help='replays of the episode for (a), (b)')
    ap.add_argument('--lockstep-duration', type=float, default=20.0,
                    help='lockstep episode for (c) (sim s; 0 skips)')
    ap.add_argument('--realtime-duration', type=float, default=20.0,
                    help='realtime episode for (c) (wall s; 0 skips)')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)
    out: dict = {'machine': machine_info(), 'plant': args.plant, 'method': args.method,
                 'episode': {'task': args.task, 'disturbance': args.disturbance, 'seed': args.seed}}

    costs = update_costs(args.method, args.seed, args.replays, args.plant, args.task,
                         args.disturbance)
    for name in ('fast', 'slow'):
        if not costs[name]:        # a method without this schedule (ssi: no slow update)
            out[name] = None
            print(f'{name} update: none')
            continue
        out[name] = {**stats_ms(np.array(costs[name])),
                     'wall_alone': stats_ms(np.array(costs[f'wall_{name}']))
                     if costs[f'wall_{name}'] else None}
        print(f"{name} update: median {out[name]['median_ms']:.2f} ms, p99 "
              f"{out[name]['p99_ms']:.2f} ms over {out[name]['n']} updates")

    latency: dict = {}
    for mode, duration in (('lockstep', args.lockstep_duration),
                           ('realtime', args.realtime_duration)):
        if duration <= 0:
            continue
        run = instrumented_run(['--plant', args.plant, '--method', args.method,
                                '--task', args.task, '--disturbance', args.disturbance,
                                '--seed', str(args.seed), '--no-record',
                                '--mode', mode, '--duration', str(duration)])
        lat = apply_latencies(run)
        if not lat:
            raise RuntimeError(f'{mode}: no update was applied (is the learner running?)')
        hist_edges = [0, 1, 2, 5, 10, 15, 20, 30, 50, 1e9]
        counts, _ = np.histogram(lat, bins=hist_edges)
        latency[mode] = {**stats_ms(np.array(lat)),
                         'histogram_ms': {f'<{e}' if e < 1e9 else f'>={hist_edges[-2]}': int(c)
                                          for e, c in zip(hist_edges[1:], counts)},
                         'mean_error': run['summary']['mean_error'],
                         'fast_updates': run['summary']['fast_updates'],
                         'slow_updates': run['summary']['slow_updates']}
        print(f"apply latency ({mode}): median {latency[mode]['median_ms']:.2f} ms, p99 "
              f"{latency[mode]['p99_ms']:.2f} ms, max {latency[mode]['max_ms']:.2f} ms over "
              f"{latency[mode]['n']} updates")
    worst = max(latency.values(), key=lambda v: v['p99_ms']) if latency else {}
    out['apply_latency'] = {**{k: worst[k] for k in ('median_ms', 'p99_ms', 'max_ms', 'n')
                               if k in worst}, **latency}
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
