#!/usr/bin/env python3
"""Benchmark of the 3D quadrotor simulator core: control steps per second, ROS-free.

Runs ``--episodes`` episodes of 1000 control steps (20 s at 50 Hz, 10 physics substeps each) of
:class:`t2s_sim.quad3d_sim.Quad3dSimulator` with the hover command, under the ``combined`` wind
with every effect on (rotor drag, motor lag, gain error, thrust noise, delayed noisy sensing),
and once with the ideal plant (no effect) for comparison. The open-loop vehicle drifts away in the
wind; the cost of a step does not depend on where it is.

Last line with ``--json``: ``{"all_effects": {"steps_per_s", "cpu_steps_per_s", "realtime_factor",
"median_ms", "p99_ms", ...}, "ideal": {...}, "machine": {...}}``. ``cpu_steps_per_s`` counts the
process's CPU time, which a loaded machine inflates less than the wall time.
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

from t2s_common.plants.quad3d import Quad3dPlant  # noqa: E402
from t2s_common.plants.quad3d_model import Quad3dParams  # noqa: E402
from t2s_sim.quad3d_effects import IDEAL_EFFECTS, Quad3dEffectsConfig, make_effects_config  # noqa: E402
from t2s_sim.quad3d_sim import QUAD3D_SIM_CONFIG, Quad3dSimulator  # noqa: E402


def measure(effects: Quad3dEffectsConfig, episodes: int, seed: int) -> dict:
    """Step times of ``episodes`` episodes under ``effects``."""
    plant = Quad3dPlant()
    params = Quad3dParams()
    times_ms: list[float] = []
    wall = cpu = 0.0
    steps = 0
    with Quad3dSimulator(QUAD3D_SIM_CONFIG, params, effects, np.random.default_rng(seed)) as sim:
        for episode in range(episodes):
            rng = np.random.default_rng(seed + episode)
            sim.reset(plant.sample_initial_state(rng, 'circle'), rng)
            w0, c0 = time.perf_counter(), time.process_time()
            while not sim.done:
                t0 = time.perf_counter()
                sim.step(params.u_hover)
                times_ms.append((time.perf_counter() - t0) * 1e3)
                steps += 1
            wall += time.perf_counter() - w0
            cpu += time.process_time() - c0
    rate = steps / wall
    return {**stats_ms(np.array(times_ms)), 'steps_per_s': rate, 'cpu_steps_per_s': steps / cpu,
            'realtime_factor': rate / QUAD3D_SIM_CONFIG.control_rate_hz, 'steps': steps}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--episodes', type=int, default=3, help='episodes of 1000 steps per case')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)
    out: dict = {'machine': machine_info()}
    for name, effects in (('all_effects', make_effects_config('combined')), ('ideal', IDEAL_EFFECTS)):
        out[name] = r = measure(effects, args.episodes, args.seed)
        print(f"{name}: {r['steps_per_s']:.0f} steps/s wall ({r['realtime_factor']:.1f}x real time), "
              f"{r['cpu_steps_per_s']:.0f} steps/s of CPU time; step median {r['median_ms']:.2f} ms, "
              f"p99 {r['p99_ms']:.2f} ms over {r['steps']} steps")
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
