#!/usr/bin/env python3
"""Conditioning of the MPC's QP along one reference-loop episode (no ROS).

Flies one episode (:meth:`t2s_tools.experiments.reference_loop.Episode.steps`, the controller on
the estimator's estimate unless ``--estimator none``) and every ``--every`` control steps, and at
every failed solve, prints the condensed Hessian's largest |entry| and condition number, the
largest spectral radius of the stages' one-interval dynamics A = dF/dx (nominal / with the
residual), the spectral norm of the horizon's transition A_{N-1}...A_0 (nominal / with the
residual), the spectral norms of the residual's Jacobians dr/dx and dr/du, its magnitude, the
eigenvalue of largest modulus of the worst stage's A and the states it lives in, the largest
entries of dr/dx and dr/du there, the fallback state and the tracking error
(:mod:`t2s_tools.experiments.conditioning`).

Last line with ``--json``: ``{"episode": {...}, "summary": {...}, "first": {...}, "samples":
[...]}`` (``first``: the step at which each figure first exceeded its threshold).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_common.core.methods import load_method  # noqa: E402
from t2s_common.plants import get_plant  # noqa: E402
from t2s_common.plants.planar_disturbance import make_disturbance_config  # noqa: E402
from t2s_tools.experiments.conditioning import first_step, probe_episode  # noqa: E402

#: Thresholds of the ``first`` report: figure -> value.
THRESHOLDS = {'h_max_abs': 1e10, 'h_cond': 1e12, 'rho_a_max': 1.05, 'phi': 1e3,
              'jx_norm_max': 10.0, 'ju_norm_max': 1.0, 'error_m': 0.3}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--plant', default='quad3d')
    ap.add_argument('--method', default='t2s')
    ap.add_argument('--task', default='circle')
    ap.add_argument('--disturbance', default='combined',
                    help='quad3d: a wind scenario; planar: a disturbance kind (scaled protocol)')
    ap.add_argument('--seed', type=int, default=100)
    ap.add_argument('--duration', type=float, default=40.0, help='episode length, s')
    ap.add_argument('--every', type=int, default=25, help='control steps between two probes')
    ap.add_argument('--estimator', choices=('ekf', 'none'), default='ekf',
                    help="fly on the estimator's estimate (ekf) or on the measurement")
    ap.add_argument('--learner-state-source', choices=('sensor', 'estimate'), default=None,
                    help="the states the learner pairs (default: the plant's, 'sensor' without "
                         'the estimator)')
    ap.add_argument('--jacobian-penalty', type=float, default=None,
                    help="the learner's jacobian_penalty (default: the method's)")
    ap.add_argument('--input-jacobian-penalty', type=float, default=None,
                    help="the learner's input_jacobian_penalty (default: the method's)")
    ap.add_argument('--quiet', action='store_true', help='print the summary only')
    ap.add_argument('--json', action='store_true', help='also print the figures as one JSON line')
    args = ap.parse_args(argv)
    plant = get_plant(args.plant)
    disturbance = args.disturbance if args.plant == 'quad3d' \
        else make_disturbance_config(args.disturbance, 'scaled')
    out = probe_episode(load_method(args.method, plant=plant), args.task, disturbance, args.seed,
                        args.duration, plant, every=args.every, estimator=args.estimator == 'ekf',
                        learner={'jacobian_penalty': args.jacobian_penalty,
                                 'input_jacobian_penalty': args.input_jacobian_penalty},
                        learner_state_source=args.learner_state_source)
    samples = out['samples']
    if not args.quiet:
        print(' step  fb st  error_m    |H|max     cond(H)  rho(A)nom rho(A)  |Phi|nom    |Phi|'
              '      |B|nom   |B|     |dr/dx|   |dr/du|    |r|   eig(A) of largest modulus, its mode; '
              'largest entries of dr/dx, dr/du')
        for s in samples:
            mode = ','.join(s['eig_mode'])
            jac = ' '.join(f'd{r}/d{c}:{v:.3g}' for r, c, v in s['jx_top'][:3] + s['ju_top'][:1]
                           if v != 0.0)
            print(f"{s['step']:5d} {'F' if s['fallback'] else '-':>3s} {s['status']:2d} "
                  f"{s['error_m']:8.4f} {s['h_max_abs']:9.3g} {s['h_cond']:11.3g} "
                  f"{s['rho_a_nom_max']:8.4f} {s['rho_a_max']:8.4f} {s['phi_nom']:9.3g} "
                  f"{s['phi']:9.3g} {s['b_nom_norm_max']:7.3g} {s['b_norm_max']:7.3g} "
                  f"{s['jx_norm_max']:9.3g} {s['ju_norm_max']:9.3g} "
                  f"{s['r_norm_max']:7.3g}  {s['eig_re']:.3g}{s['eig_im']:+.3g}j ({mode}); {jac}",
                  flush=True)
    first = {key: first_step(samples, key, thr) for key, thr in THRESHOLDS.items()}
    summary = out['summary']
    print(f"{args.method} {args.task} {args.disturbance} seed {args.seed}: mean error "
          f"{summary['mean_error_m']:.4f} m over {summary['steps']} steps ({summary['reason']}); "
          f"fallbacks {summary['fallbacks']}, fallback_steps {summary['fallback_steps']}, "
          f"gate_refusals {summary['gate_refusals']}, failed_solves {summary['failed_solves']}, "
          f"thrust_rate_rms {summary['thrust_rate_rms']:.4f}")
    print('first step above: ' + ', '.join(f'{k} > {THRESHOLDS[k]:g}: {v}' for k, v in first.items()))
    solved = [s for s in samples if s['status'] == 0]
    if solved:
        print(f"largest over the solved samples: |H| {max(s['h_max_abs'] for s in solved):.3g}, "
              f"rho(A) {max(s['rho_a_max'] for s in solved):.4f}, "
              f"|dr/dx| {max(s['jx_norm_max'] for s in solved):.3g}, "
              f"|dr/du| {max(s['ju_norm_max'] for s in solved):.3g}")
    if args.json:
        print(json.dumps({'episode': vars(args), 'summary': summary, 'first': first,
                          'thresholds': THRESHOLDS, 'samples': samples}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
