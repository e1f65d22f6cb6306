#!/usr/bin/env python3
"""Benchmark of the MPC step (issue 6, target 1): the real-time-iteration step with the t2s residual
and with the nominal model in a closed loop, against a naive nlpsol/IPOPT formulation.

* Closed loop: the PyBullet plant, the method's :class:`~t2s_controller.controller.Controller` and,
  for t2s, the :class:`~t2s_learner.learner.Learner` on its schedule (a fast update every 10 steps,
  a slow one every 25), exactly as in the reference loop. Timed per step: ``Controller.solve``
  (apply the queued weights + one RTI step), wall clock.
* Build: the MPC built in an empty cache (code generation + C compiler), then again (cached
  library), and the first call (cold start: rollout + ``init_iterations`` Gauss-Newton steps).
* Naive: the same OCP (multiple shooting, RK4, the residual network in every stage with theta as a
  parameter) as an NLP solved to convergence by IPOPT with the exact Hessian through the network.

Prints a summary, and with ``--json`` one JSON line (last line):
``{"residual": {"median_ms", "p99_ms", ...}, "nominal": {...}, "naive": {"median_ms", ...},
"speedup_vs_naive", "build": {...}, "machine": {...}}``.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from t2s_common.core.disturbance import Disturbance, make_disturbance_config  # noqa: E402
from t2s_common.core.methods import MethodConfig, load_method  # noqa: E402
from t2s_common.core.model import NU, NX, PlantParams, as_transmitted  # noqa: E402
from t2s_common.core.residual import casadi_residual, time_embedding_batch  # noqa: E402
from t2s_controller.controller import Controller  # noqa: E402
from t2s_controller.mpc import CACHE_ENV, MpcConfig, stage_step  # noqa: E402
from t2s_sim.simulator import SimConfig, Simulator, sample_initial_state  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402


def closed_loop(method: MethodConfig, steps: int, seed: int, task: str = 'stabilization',
                disturbance: str = 'periodic', snapshot_steps: tuple[int, ...] = ()) -> dict:
    """Run ``steps`` closed-loop steps; returns per-step controller times (wall and CPU), the first
    call, and at ``snapshot_steps`` the state, time, weights and RTI command (for the naive solver).
    """
    plant = PlantParams()
    dt_s = 0.02
    duration_s = steps * dt_s
    rng = np.random.default_rng(seed)
    dist = make_disturbance_config(disturbance, 'scaled')
    x0 = sample_initial_state(rng)
    sim = Simulator(SimConfig(duration_s=duration_s), plant, Disturbance(dist, rng))
    sim.reset(x0)
    controller = Controller(MpcConfig(control_period_s=dt_s), plant, method, task, duration_s,
                            dist if method.oracle else None)
    learner = None
    if method.network is not None:
        from t2s_learner.learner import Learner, LearnerConfig
        learner = Learner(LearnerConfig(method=method, dt_s=dt_s, seed=seed), plant)
        for ws in learner.initial_weight_sets():
            controller.offer(ws)
    x = as_transmitted(sim.state())
    wall_ms, cpu_ms, mpc_ms, updates = [], [], [], 0
    first_ms = None
    snapshots = []
    try:
        for k in range(steps):
            if k in snapshot_steps:
                snapshots.append({'step': k, 'x': x.copy(), 't_s': k * dt_s,
                                  'theta': controller.mpc.weights()})
            c0 = time.thread_time()
            t0 = time.perf_counter()
            result, applied = controller.solve(x, k * dt_s)
            elapsed = (time.perf_counter() - t0) * 1e3
            cpu = (time.thread_time() - c0) * 1e3
            if snapshots and snapshots[-1]['step'] == k:
                snapshots[-1]['u_rti'] = result.u.copy()
            if result.status != 0:
                raise RuntimeError(f'step {k}: MPC failed ({result.qp_status})')
            updates += sum(1 for a in applied if a.version > 0)
            if k == 0:
                first_ms = elapsed
            else:
                wall_ms.append(elapsed)
                cpu_ms.append(cpu)
                mpc_ms.append(result.solve_ms)
            step = sim.step(result.u)
            x_next = as_transmitted(step.state)
            if learner is not None:
                i = learner.add_transition(x, step.applied_u, x_next, k * dt_s)
                for upd in learner.update(i, step=k):
                    for ws in upd.weight_sets:
                        reason = controller.offer(ws)
                        if reason is not None:
                            raise RuntimeError(reason)
            x = x_next
    finally:
        sim.close()
    return {'wall_ms': np.array(wall_ms), 'cpu_ms': np.array(cpu_ms), 'mpc_ms': np.array(mpc_ms),
            'first_call_ms': first_ms, 'updates_applied': updates, 'controller': controller,
            'snapshots': snapshots}


def build_times(method: MethodConfig) -> dict:
    """Constructor time with an empty cache (compile) and with the library cached."""
    plant = PlantParams()
    old = os.environ.get(CACHE_ENV)
    out = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            os.environ[CACHE_ENV] = tmp
            for label in ('cold_cache', 'cached'):
                t0 = time.perf_counter()
                c = Controller(MpcConfig(), plant, method, 'stabilization', 20.0)
                info = c.mpc.build_info
                out[label] = {'build_s': time.perf_counter() - t0, 'compile_s': info.compile_s,
                              'compiled': info.compiled, 'cache_hit': info.cache_hit}
        t0 = time.perf_counter()
        Controller(MpcConfig(compile=False), plant, method, 'stabilization', 20.0)
        out['uncompiled'] = {'build_s': time.perf_counter() - t0}
    finally:
        if old is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = old
    return out


def naive_solver(method: MethodConfig, config: MpcConfig, plant: PlantParams, kind: str = 'SX'):
    """nlpsol/IPOPT on the full multiple-shooting OCP with the exact Hessian through the network.

    ``kind`` 'SX': everything expanded into scalar expressions (the textbook formulation);
    'MX': the network kept as matrix operations.

    Returns ``solve(x0, t_s, theta, xref) -> (u0, stats)``.
    """
    spec = method.network
    n, dt = config.horizon_steps, config.dt_s
    sym = {'SX': ca.SX, 'MX': ca.MX}[kind]
    res = casadi_residual(spec, kind)
    step = stage_step(plant, dt)
    xs = sym.sym('X', NX, n + 1)
    us = sym.sym('U', NU, n)
    x0 = sym.sym('x0', NX)
    theta = sym.sym('theta', spec.n_params)
    psi = sym.sym('psi', spec.embed_dim, n)
    xref = sym.sym('xref', NX, n + 1)
    p_stage = ca.DM([0.0, plant.mass_kg])
    q, r = ca.diag(ca.DM(config.q_diag)), ca.diag(ca.DM(config.r_diag))
    cost = 0
    g = [xs[:, 0] - x0]
    for k in range(n):
        e = xs[:, k] - xref[:, k]
        cost += ca.mtimes([e.T, q, e]) + ca.mtimes([us[:, k].T, r, us[:, k]])
        r_k = res(xs[:, k], us[:, k], psi[:, k], theta)
        g.append(step(xs[:, k], us[:, k], p_stage, r_k) - xs[:, k + 1])
    e = xs[:, n] - xref[:, n]
    cost += ca.mtimes([e.T, q, e])
    w = ca.vertcat(ca.vec(xs), ca.vec(us))
    par = ca.vertcat(x0, theta, ca.vec(psi), ca.vec(xref))
    solver = ca.nlpsol('naive', 'ipopt', {'x': w, 'p': par, 'f': cost, 'g': ca.vertcat(*g)},
                       {'ipopt.print_level': 0, 'print_time': False, 'ipopt.sb': 'yes',
                        'ipopt.hessian_approximation': 'exact'})
    nx_w = NX * (n + 1)
    lbw = np.concatenate([np.full(nx_w, -np.inf), np.tile(plant.u_min, n)])
    ubw = np.concatenate([np.full(nx_w, np.inf), np.tile(plant.u_max, n)])

    def solve(x_now: np.ndarray, t_s: float, theta_now: np.ndarray, ref: np.ndarray):
        tau = t_s + dt * np.arange(n)
        psi_now = time_embedding_batch(tau, spec.embed_dim).T
        w0 = np.concatenate([np.tile(x_now, n + 1), np.full(NU * n, plant.hover_thrust_n)])
        p_now = np.concatenate([x_now, theta_now, psi_now.ravel(order='F'), ref.T.ravel(order='F')])
        sol = solver(x0=w0, p=p_now, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
        st = solver.stats()
        return np.array(sol['x']).ravel()[nx_w:nx_w + NU], st

    return solve


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--steps', type=int, default=1000, help='closed-loop steps per method (>= 1000)')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--naive-solves', type=int, default=5,
                    help='IPOPT solves to time (closed-loop states at steps 0, 10, 50, N/2, N-1)')
    ap.add_argument('--naive-kind', default='SX', choices=('SX', 'MX'),
                    help='symbols of the naive NLP (SX: fully expanded, the textbook way)')
    ap.add_argument('--no-build', action='store_true', help='skip the empty-cache build timing')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)

    out: dict = {'machine': machine_info(), 'steps': args.steps}
    t2s, nominal = load_method('t2s'), load_method('nominal')
    if not args.no_build:
        out['build'] = {'t2s': build_times(t2s), 'nominal': build_times(nominal)}

    loops = {}
    snap = tuple(sorted({0, 10, 50, args.steps // 2, args.steps - 1}))
    for name, method in (('residual', t2s), ('nominal', nominal)):
        loop = closed_loop(method, args.steps, args.seed,
                           snapshot_steps=snap if name == 'residual' else ())
        loops[name] = loop
        out[name] = {**stats_ms(loop['wall_ms']), 'cpu': stats_ms(loop['cpu_ms']),
                     'mpc_only': stats_ms(loop['mpc_ms']),
                     'first_call_ms': loop['first_call_ms'],
                     'updates_applied': loop['updates_applied'],
                     'compiled': loop['controller'].mpc.build_info.compiled}

    # Naive: the same OCP at states of the residual closed loop (the transient at the start and the
    # later hover), with the weights in use there, each solved from a cold initial guess.
    ctrl = loops['residual']['controller']
    cfg = ctrl.mpc.config
    t0 = time.perf_counter()
    solve = naive_solver(t2s, cfg, PlantParams(), args.naive_kind)
    naive_build_s = time.perf_counter() - t0
    solves = []
    for snapshot in loops['residual']['snapshots'][:max(1, args.naive_solves)]:
        ref = ctrl.reference.horizon(snapshot['t_s'], cfg.dt_s, cfg.horizon_steps + 1)
        t0 = time.perf_counter()
        u0, st = solve(snapshot['x'], snapshot['t_s'], snapshot['theta'], ref)
        solves.append({'step': snapshot['step'], 'ms': (time.perf_counter() - t0) * 1e3,
                       'iterations': int(st.get('iter_count', -1)),
                       'status': str(st.get('return_status', '')), 'u0_naive': u0.tolist(),
                       'u0_rti': snapshot['u_rti'].tolist()})
    out['naive'] = {**stats_ms(np.array([s_['ms'] for s_ in solves])), 'kind': args.naive_kind,
                    'build_s': naive_build_s, 'solves': solves}
    out['speedup_vs_naive'] = out['naive']['median_ms'] / out['residual']['median_ms']

    r, nm, nv = out['residual'], out['nominal'], out['naive']
    print(f"residual (t2s, {r['n']} steps, {r['updates_applied']} updates applied): median "
          f"{r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, first call {r['first_call_ms']:.1f} ms")
    print(f"nominal: median {nm['median_ms']:.3f} ms, p99 {nm['p99_ms']:.3f} ms, first call "
          f"{nm['first_call_ms']:.1f} ms")
    print(f"naive nlpsol/IPOPT ({nv['kind']}, exact Hessian, built in {nv['build_s']:.1f} s): median "
          f"{nv['median_ms']:.0f} ms over steps {[s_['step'] for s_ in nv['solves']]} (ms "
          f"{[round(s_['ms']) for s_ in nv['solves']]}, iterations "
          f"{[s_['iterations'] for s_ in nv['solves']]}) -> speedup {out['speedup_vs_naive']:.0f}x")
    print(f"CPU time per step (excludes preemption by other load): residual median "
          f"{r['cpu']['median_ms']:.3f} ms p99 {r['cpu']['p99_ms']:.3f} ms; nominal median "
          f"{nm['cpu']['median_ms']:.3f} ms p99 {nm['cpu']['p99_ms']:.3f} ms")
    if 'build' in out:
        for m, b in out['build'].items():
            print(f"build {m}: empty cache {b['cold_cache']['build_s']:.2f} s (compiler "
                  f"{b['cold_cache']['compile_s']:.2f} s), cached {b['cached']['build_s']:.2f} s, "
                  f"uncompiled {b['uncompiled']['build_s']:.2f} s")
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
