#!/usr/bin/env python3
"""Benchmark of the MPC step: the real-time-iteration step with a learned residual (``--method``,
default t2s) and with the nominal model in a closed loop, against the same problem built with
do-mpc.

* Plant (``--plant``): ``planar`` (default; the stabilization task under the periodic
  disturbance) or ``quad3d`` (the circle under the ``combined`` wind, the protocol's motors and
  sensing, the one-step measurement delay compensated).
* Closed loop: the plant's PyBullet simulator, the method's
  :class:`~t2s_controller.controller.Controller` and, for the learned method, the
  :class:`~t2s_learner.learner.Learner` on its schedule, in the reference loop
  (:meth:`~t2s_tools.experiments.reference_loop.Episode.steps`). Timed per step:
  ``Controller.solve`` (apply the queued weights + one RTI step), wall clock.
* Build: the MPC built in an empty cache (code generation + C compiler), then again (cached
  library), and uncompiled.
* do-mpc (``pip install --no-deps do-mpc==5.1.2 scipy pandas``; skipped with a message if it is
  missing): the same optimal control problem - horizon, weights, input bounds, the RK4 interval as
  a discrete-time model, nominal or nominal + the residual network as CasADi expressions with its
  weights as a parameter and the time embedding and reference as time-varying parameters - built
  with ``do_mpc.controller.MPC`` and solved to convergence by its default IPOPT. Timed:
  ``MPC.make_step`` at states of the closed loop (steps 0, 10, 50, N/2, N-2): once from do-mpc's
  initial guess (the state everywhere, hover thrust: ``cold``), and once at the next step's state
  from its own previous solution (``warm``, how do-mpc runs in a loop). ``speedup_vs_do_mpc`` is
  do-mpc's warm median over the RTI step's median.

Prints a summary, and with ``--json`` one JSON line (last line):
``{"residual": {"median_ms", "p99_ms", ...}, "nominal": {...}, "do_mpc": {"residual": {...},
"nominal": {...}} (or {"skipped": reason}), "speedup_vs_do_mpc": {"residual", "nominal"},
"build": {...}, "machine": {...}}``.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import numpy as np  # noqa: E402

from t2s_common.core.methods import LEARNED_METHODS, MethodConfig, load_method  # noqa: E402
from t2s_common.core.network import time_embedding  # noqa: E402
from t2s_common.core.network_casadi import casadi_residual  # noqa: E402
from t2s_common.core.weights import WeightSet  # noqa: E402
from t2s_common.plants import PLANTS, Plant, get_plant  # noqa: E402
from t2s_controller.compiled import CACHE_ENV  # noqa: E402
from t2s_controller.controller import Controller  # noqa: E402
from t2s_controller.factory import mpc_config_for  # noqa: E402
from t2s_controller.mpc import MpcConfig, mpc_model  # noqa: E402
from t2s_controller.mpc_functions import stage_step  # noqa: E402
from t2s_tools.experiments.reference_loop import start_episode  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402


def closed_loop(method: MethodConfig, steps: int, seed: int, plant: Plant | None = None,
                snapshot_steps: tuple[int, ...] = ()) -> dict:
    """Run ``steps`` closed-loop steps of ``plant`` (default planar) in its benchmark episode
    (``plant.benchmark_condition``); returns per-step controller times (wall and CPU), the first
    call, and at ``snapshot_steps`` the state, time, weights and RTI command (for do-mpc).
    """
    plant = plant or get_plant('planar')
    task, kind = plant.benchmark_condition
    disturbance = plant.disturbance_config(kind)
    wall_ms, cpu_ms, mpc_ms, updates = [], [], [], 0
    first_ms = None
    snapshots = []

    def offer(controller: Controller, ws: WeightSet) -> None:
        reason = controller.offer(ws)
        if reason is not None:
            raise RuntimeError(reason)

    duration_s = steps * 0.02   # the protocol's 50 Hz control
    with start_episode(method, task, disturbance, seed, duration_s, plant=plant) as ep:
        controller = ep.controller
        # The weights the next solve starts from (it applies the queued sets first).
        theta = controller.mpc.weights()
        for s in ep.steps(offer):
            if s.k in snapshot_steps:
                snapshots.append({'step': s.k, 'x': s.x.copy(), 't_s': s.t_s, 'theta': theta,
                                  'u_rti': s.result.u.copy()})
            if s.result.status != 0:
                raise RuntimeError(f'step {s.k}: MPC failed ({s.result.qp_status})')
            updates += sum(1 for a in s.applied if a.version > 0)
            if s.k == 0:
                first_ms = s.solve_wall_ms
            else:
                wall_ms.append(s.solve_wall_ms)
                cpu_ms.append(s.solve_cpu_ms)
                mpc_ms.append(s.result.solve_ms)
            if s.k + 1 in snapshot_steps:
                theta = controller.mpc.weights()
    return {'wall_ms': np.array(wall_ms), 'cpu_ms': np.array(cpu_ms), 'mpc_ms': np.array(mpc_ms),
            'first_call_ms': first_ms, 'updates_applied': updates, 'controller': controller,
            'snapshots': snapshots}


def build_times(method: MethodConfig, plant: Plant) -> dict:
    """Constructor time with an empty cache (compile) and with the library cached."""
    task = plant.benchmark_condition[0]
    old = os.environ.get(CACHE_ENV)
    out = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            os.environ[CACHE_ENV] = tmp
            for label in ('cold_cache', 'cached'):
                t0 = time.perf_counter()
                c = Controller(mpc_config_for(plant), plant, method, task, 20.0)
                info = c.mpc.build_info
                out[label] = {'build_s': time.perf_counter() - t0, 'compile_s': info.compile_s,
                              'compiled': info.compiled, 'cache_hit': info.cache_hit}
        t0 = time.perf_counter()
        Controller(mpc_config_for(plant, compile=False), plant, method, task, 20.0)
        out['uncompiled'] = {'build_s': time.perf_counter() - t0}
    finally:
        if old is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = old
    return out


#: How to install do-mpc for this benchmark without touching the pinned packages.
DO_MPC_INSTALL = 'pip install --no-deps do-mpc==5.1.2 scipy pandas'


def do_mpc_controller(method: MethodConfig, config: MpcConfig, plant: Plant, reference):
    """The MPC problem of :class:`~t2s_controller.mpc.Mpc` built with do-mpc.

    Discrete-time model ``x+ = F(x, u)`` (the MPC's RK4 interval, nominal stage parameters), with
    the residual network (SX expressions of :func:`~t2s_common.core.network_casadi.casadi_residual`)
    for a learning method: weights ``theta`` a parameter (one scenario), the time embedding and the
    reference time-varying parameters. Stage cost ``|x - xref|_Q^2 + |u|_R^2``, terminal cost
    ``|x_N - xref_N|_Q^2``, input bounds; do-mpc's default IPOPT, output suppressed.

    Returns ``solve(x, t_s, theta, cold) -> (u0, stats)`` or raises ``ImportError``.
    """
    import do_mpc  # optional dependency (DO_MPC_INSTALL): only this comparison needs it

    spec = method.network
    model_mpc = mpc_model(plant)
    nx, nu = model_mpc.nx, model_mpc.nu
    n, dt = config.horizon_steps, config.dt_s
    model = do_mpc.model.Model('discrete')
    x = model.set_variable('_x', 'x', shape=(nx, 1))
    u = model.set_variable('_u', 'u', shape=(nu, 1))
    xref = model.set_variable('_tvp', 'xref', shape=(nx, 1))
    if spec is not None:
        psi = model.set_variable('_tvp', 'psi', shape=(spec.embed_dim, 1))
        theta = model.set_variable('_p', 'theta', shape=(spec.n_params, 1))
        r = casadi_residual(spec, 'SX')(x[:, 0], u[:, 0], psi, theta)
    else:
        r = np.zeros(model_mpc.n_residual)
    model.set_rhs('x', stage_step(model_mpc, dt)(x, u, model_mpc.stage_params, r))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.set_param(n_horizon=n, t_step=dt, store_full_solution=False)
    mpc.settings.supress_ipopt_output()
    q, rr = np.diag(config.q_diag), np.diag(config.r_diag)
    e = x - xref
    du = u - model_mpc.u_safe if config.input_cost_about_safe else u
    mpc.set_objective(mterm=e.T @ q @ e, lterm=e.T @ q @ e + du.T @ rr @ du)
    mpc.bounds['lower', '_u', 'u'] = model_mpc.u_min
    mpc.bounds['upper', '_u', 'u'] = model_mpc.u_max
    now = {'t_s': 0.0, 'theta': np.zeros(spec.n_params if spec is not None else 0)}
    tvp = mpc.get_tvp_template()

    def tvp_fun(_t):
        ref = reference(now['t_s'], dt, n + 1)
        for k in range(n + 1):
            tvp['_tvp', k, 'xref'] = ref[k]
            if spec is not None:
                tvp['_tvp', k, 'psi'] = time_embedding(now['t_s'] + k * dt, spec.embed_dim)
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    if spec is not None:
        p_template = mpc.get_p_template(1)

        def p_fun(_t):
            p_template['_p', 0] = now['theta']
            return p_template

        mpc.set_p_fun(p_fun)
    mpc.setup()

    def solve(x_now: np.ndarray, t_s: float, theta_now: np.ndarray, cold: bool):
        now['t_s'], now['theta'] = t_s, theta_now
        if cold:
            mpc.x0 = x_now
            mpc.u0 = model_mpc.u_safe
            mpc.set_initial_guess()
        u0 = mpc.make_step(x_now).ravel()
        return u0, mpc.solver_stats

    return solve


def time_do_mpc(method: MethodConfig, loop: dict, config: MpcConfig, reference) -> dict:
    """do-mpc's ``make_step`` at the loop's snapshot pairs (cold at step k, warm at k + 1)."""
    t0 = time.perf_counter()
    solve = do_mpc_controller(method, config, loop['controller'].plant, reference)
    build_s = time.perf_counter() - t0
    snaps = {s_['step']: s_ for s_ in loop['snapshots']}
    solves = []
    for k in sorted(snaps):
        if k + 1 not in snaps or k - 1 in snaps:
            continue
        for step, cold in ((k, True), (k + 1, False)):
            s_ = snaps[step]
            t0 = time.perf_counter()
            u0, st = solve(s_['x'], s_['t_s'], s_['theta'], cold)
            solves.append({'step': step, 'cold': cold, 'ms': (time.perf_counter() - t0) * 1e3,
                           'iterations': int(st.get('iter_count', -1)),
                           'status': str(st.get('return_status', '')), 'u0_do_mpc': u0.tolist(),
                           'u0_rti': s_['u_rti'].tolist()})
    out = {'build_s': build_s, 'solves': solves}
    for label, cold in (('cold', True), ('warm', False)):
        out[label] = stats_ms(np.array([s_['ms'] for s_ in solves if s_['cold'] == cold]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--steps', type=int, default=1000, help='closed-loop steps per method (>= 1000)')
    ap.add_argument('--plant', choices=PLANTS, default='planar', help='the vehicle (default planar)')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--method', choices=LEARNED_METHODS, default='t2s',
                    help='the learned method of the residual loop (default t2s)')
    ap.add_argument('--no-do-mpc', action='store_true', help='skip the do-mpc comparison')
    ap.add_argument('--no-build', action='store_true', help='skip the empty-cache build timing')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)

    plant = get_plant(args.plant)
    out: dict = {'machine': machine_info(), 'steps': args.steps, 'plant': plant.name}
    learned, nominal = load_method(args.method, plant=plant), load_method('nominal', plant=plant)
    out['method'] = args.method
    if not args.no_build:
        out['build'] = {args.method: build_times(learned, plant), 'nominal': build_times(nominal, plant)}

    loops = {}
    snap = tuple(sorted({k for s_ in (0, 10, 50, args.steps // 2, args.steps - 2)
                         for k in (s_, s_ + 1) if 0 <= k < args.steps}))
    for name, method in (('residual', learned), ('nominal', nominal)):
        loop = closed_loop(method, args.steps, args.seed, plant, snapshot_steps=snap)
        loops[name] = loop
        out[name] = {**stats_ms(loop['wall_ms']), 'cpu': stats_ms(loop['cpu_ms']),
                     'mpc_only': stats_ms(loop['mpc_ms']),
                     'first_call_ms': loop['first_call_ms'],
                     'updates_applied': loop['updates_applied'],
                     'compiled': loop['controller'].mpc.build_info.compiled}

    # do-mpc: the same problem at states of each closed loop (the transient at the start and the
    # later hover), with the weights in use there.
    out['do_mpc'] = {}
    try:
        import do_mpc  # noqa: F401
    except ImportError:
        reason = f'do-mpc is not installed ({DO_MPC_INSTALL})'
        out['do_mpc'] = {'skipped': reason}
        print(f'do-mpc comparison skipped: {reason}')
    if args.no_do_mpc:
        out['do_mpc'] = {'skipped': '--no-do-mpc'}
    if 'skipped' not in out['do_mpc']:
        out['speedup_vs_do_mpc'] = {}
        for name, method in (('residual', learned), ('nominal', nominal)):
            ctrl = loops[name]['controller']
            d = time_do_mpc(method, loops[name], ctrl.mpc.config, ctrl.reference.horizon)
            out['do_mpc'][name] = d
            out['speedup_vs_do_mpc'][name] = d['warm']['median_ms'] / out[name]['median_ms']

    r, nm = out['residual'], out['nominal']
    print(f"residual ({args.method}, {r['n']} steps, {r['updates_applied']} updates applied): median "
          f"{r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, first call {r['first_call_ms']:.1f} ms")
    print(f"nominal: median {nm['median_ms']:.3f} ms, p99 {nm['p99_ms']:.3f} ms, first call "
          f"{nm['first_call_ms']:.1f} ms")
    for name, d in out['do_mpc'].items():
        if name == 'skipped':
            continue
        print(f"do-mpc {name} (MPC.make_step, IPOPT to convergence, built in {d['build_s']:.1f} s): "
              f"warm median {d['warm']['median_ms']:.1f} ms, cold median "
              f"{d['cold']['median_ms']:.1f} ms at steps {[s_['step'] for s_ in d['solves']]} "
              f"(iterations {[s_['iterations'] for s_ in d['solves']]}) -> speedup "
              f"{out['speedup_vs_do_mpc'][name]:.0f}x")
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
