"""The parameters of an episode's nodes, from ``run_stack.py``'s arguments.

:func:`node_params` turns the arguments into each node's parameters and validates them with the
nodes' own tables (:func:`param_tables`) before anything is spawned; :func:`handshake_params` and
:func:`viewer_params` add the start-up handshake counts (how many subscribers each node waits for
on its outputs). Also every plant's tasks and disturbances, and the nodes' parameter files.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from t2s_common.core.config import config_dir
from t2s_common.core.methods import load_method, method_estimated_disturbance
from t2s_common.plants import PLANTS, Plant, get_plant
from t2s_common.ros.params import ParameterError, defaults, thrust_bounds, validate
from t2s_controller.controller_node_params import PARAMS as CONTROLLER_PARAMS
from t2s_controller.estimator_node import PARAMS as ESTIMATOR_PARAMS
from t2s_learner.learner_node_params import PARAMS as LEARNER_PARAMS
from t2s_sim.sim_node import PARAMS as SIM_PARAMS
from t2s_sim.sim_node import resolve_params

NAN = float('nan')
#: Node processes, in start order, and their ROS node names.
NODE_NAMES = {'controller': 'controller_node', 'learner': 'learner_node',
              'estimator': 'estimator_node', 'sim': 'sim_node'}
#: Every plant's tasks and disturbances (the command line's choices).
ALL_TASKS = tuple(dict.fromkeys(t for n in PLANTS for t in get_plant(n).tasks))
ALL_DISTURBANCES = tuple(dict.fromkeys(d for n in PLANTS for d in get_plant(n).disturbances))


def param_tables() -> dict[str, tuple]:
    """The nodes' parameter tables."""
    return {'sim': SIM_PARAMS, 'controller': CONTROLLER_PARAMS, 'learner': LEARNER_PARAMS,
            'estimator': ESTIMATOR_PARAMS}


def node_params(args: argparse.Namespace) -> dict[str, dict]:
    """Parameters of each node for this episode (validated against the nodes' own tables).

    The episode (mode, length, seed, task, disturbance) goes to the simulator only; the controller
    and learner follow its announcement. With the estimator node the controller flies on its
    estimate and the learner's samples are the plant's
    :attr:`~t2s_common.plants.Plant.learner_state_source`; a method that holds the estimator's
    disturbance estimate (``dob``) needs the estimator node, which then publishes it. Raises
    :class:`ParameterError` naming a bad value.
    """
    physics = getattr(args, 'physics_rate', None)
    sim = {'plant': getattr(args, 'plant', 'planar'), 'mode': args.mode,
           'duration_s': float(args.duration), 'seed': int(args.seed),
           'task': args.task, 'physics_rate_hz': NAN if physics is None else float(physics),
           'disturbance': args.disturbance, 'protocol': args.protocol,
           'amplitude': NAN if args.A is None else float(args.A),
           'period_s': NAN if args.period is None else float(args.period),
           'slope': NAN if args.slope is None else float(args.slope),
           'noise_std': NAN if args.noise_std is None else float(args.noise_std)}
    ctrl = {'method': args.method, 'horizon_s': float(args.horizon_s)}
    bounds = {name: float(value) for name, value in (('thrust_min_n', args.thrust_min),
                                                      ('thrust_max_n', args.thrust_max))
              if value is not None}
    sim.update(bounds)
    ctrl.update(bounds)
    learner = {'method': args.method}
    estimates = getattr(args, 'estimator', 'none') == 'ekf'
    if estimates:   # the controller flies on the estimate; the learner takes the plant's choice
        ctrl['state_source'] = 'estimate'
        learner['state_source'] = get_plant(sim['plant']).learner_state_source
    estimator = {}
    try:
        holds_estimate = method_estimated_disturbance(args.method, get_plant(sim['plant']))
    except ValueError as exc:
        raise ParameterError(str(exc)) from None
    if holds_estimate:
        if not estimates:
            raise ParameterError(f'method {args.method} needs the estimator\'s disturbance '
                                 'estimate: run it with the estimator (--estimator ekf)')
        estimator['publish_disturbance'] = True
    tables = param_tables()
    extra = getattr(args, 'node_param', None) or {}
    for name, values in extra.items():
        unknown = sorted(set(values) - {spec.name for spec in tables[name]})
        if unknown:
            raise ParameterError(f'--node-param: {name} has no parameter {", ".join(unknown)}')
    out = {'sim': sim, 'controller': ctrl, 'learner': learner,
           **({'estimator': estimator} if estimates else {})}
    for name, values in out.items():
        values.update(extra.get(name, {}))
        kinds = {spec.name: type(spec.default) for spec in tables[name]}
        for key, value in values.items():  # 500 for a float parameter: 500.0
            if kinds.get(key) is float and isinstance(value, int) and not isinstance(value, bool):
                values[key] = float(value)
    checks = ['sim', 'controller'] + (['learner'] if method_learns(args.method) else []) \
        + (['estimator'] if estimates else [])
    for name in checks:
        validate(tables[name], {**defaults(tables[name]), **out[name]})
    # what the sim and controller build their plant from (NaN bounds: the plant's)
    plant = get_plant(out['sim']['plant'])
    resolve_params({**defaults(tables['sim']), **out['sim']}, plant)
    thrust_bounds({**defaults(tables['controller']), **out['controller']},
                  float(plant.u_min[0]), float(plant.u_max[0]))
    return out


def method_learns(method: str) -> bool:
    """Whether ``method`` has a network (its episodes run a learner node)."""
    return load_method(method).network is not None


def method_oracle_measured(method: str, plant: Plant, sim_params: dict) -> bool:
    """Whether the controller of ``method`` takes the disturbance topic: an oracle without a
    disturbance schedule (:meth:`~t2s_common.plants.Plant.oracle_schedule`).
    """
    return (load_method(method).oracle
            and plant.oracle_schedule(plant.oracle_truth(sim_params)) is None)


def handshake_params(params: dict[str, dict], learns: bool, rec: int,
                     oracle_measured: bool = False) -> dict[str, dict]:
    """Each node's parameters with the start-up handshake counts: a node takes its inputs only once
    its outputs have all their subscribers (the monitor, the recorder if ``rec``, the next node),
    so each of them sees step 0. With an estimator node it takes the states in the controller's
    place and the applied commands too, and its estimate waits for the controller (and the
    recorder, and a learner with ``state_source`` 'estimate', which then takes no sensor states),
    and its disturbance wrench, if it publishes one, for the controller and the recorder.
    ``oracle_measured``: the controller takes the disturbance topic (an oracle of a plant without
    a disturbance schedule).
    """
    est = int('estimator' in params)
    on_estimate = int(learns and params['learner'].get('state_source', 'sensor') == 'estimate')
    out = {
        'controller': {**params['controller'], 'wait_output_subscribers': 1 + rec},
        'learner': {**params['learner'], 'wait_output_subscribers': 1 + rec},
        'sim': {**params['sim'], 'wait_subscribers':                  # ctrl/est, monitor
                2 + int(learns) - on_estimate + rec,
                'wait_applied_subscribers': 1 + int(learns) + rec + est,     # monitor
                'wait_output_subscribers': rec,                               # /clock
                'wait_truth_subscribers': 1 + rec,                            # monitor
                'wait_disturbance_subscribers': rec + int(oracle_measured)},
    }
    if est:
        out['estimator'] = {**params['estimator'],
                            'wait_output_subscribers': 1 + rec + on_estimate,
                            **({'wait_disturbance_subscribers': 1 + rec}
                               if params['estimator'].get('publish_disturbance') else {})}
    return out


def viewer_params(args: argparse.Namespace, params: dict[str, dict]) -> dict[str, dict]:
    """``--viz``/``--live``: the handshake parameters counting the markers node and the live bridge
    as subscribers (so the simulator waits for them and they see step 0, and none of them stands
    in for the monitor or recorder).
    """
    if not (args.viz or args.live is not None):
        return params
    live = int(args.live is not None)
    sim = params['sim']
    return {**params,
            'controller': {**params['controller'], 'wait_output_subscribers':
                           params['controller']['wait_output_subscribers'] + live},
            'learner': {**params['learner'], 'wait_output_subscribers':
                        params['learner']['wait_output_subscribers'] + live},
            'sim': {**sim, 'wait_subscribers': sim['wait_subscribers'] + live,
                    'wait_applied_subscribers': sim['wait_applied_subscribers'] + 1 + live,
                    'wait_output_subscribers': sim['wait_output_subscribers'] + live,
                    'wait_truth_subscribers': sim['wait_truth_subscribers'] + 1 + live,
                    'wait_disturbance_subscribers':
                        sim['wait_disturbance_subscribers'] + 1 + live}}


def param_files() -> dict[str, Path]:
    """Each node's parameter file (``config/<node>_node.yaml`` of its package)."""
    return {name: config_dir(pkg, __import__(pkg).__file__) / f'{name}_node.yaml'
            for name, pkg in (('sim', 't2s_sim'), ('controller', 't2s_controller'),
                              ('learner', 't2s_learner'), ('estimator', 't2s_controller'))}
