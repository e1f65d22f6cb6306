"""The controller node's parameters: the table (a default, a description and a check for each)
and how the ones left to the episode take the simulator's announced values (:func:`episode_params`).
"""
from __future__ import annotations

from t2s_common.core.methods import METHODS
from t2s_common.plants import PLANTS, get_plant
from t2s_common.plants.planar_disturbance import DISTURBANCE_KINDS, PROTOCOLS
from t2s_common.ros.managed import AUTOSTART, follows
from t2s_common.ros.params import ParamSpec, nan_or, non_negative, number_list, one_of, positive
from t2s_common.ros.scheduling import SCHEDULING_PARAMS

NAN = float('nan')


def _int_at_least(lo: int):
    return lambda v: None if isinstance(v, int) and v >= lo else f'must be an integer >= {lo}'


def _or_follow(check):
    """Check: '' / NaN ("as the episode says") or passes ``check``."""
    return lambda v: None if follows(v) else check(v)


def _union(*groups) -> tuple[str, ...]:
    return tuple(dict.fromkeys(name for group in groups for name in group))


#: Tasks and disturbances of every plant (the plant of the episode checks its own at build time).
ALL_TASKS = _union(*(get_plant(name).tasks for name in PLANTS))
ALL_DISTURBANCES = _union(*(get_plant(name).disturbances for name in PLANTS))

#: Parameters that follow the episode announced by the simulator unless set ('' / NaN / -1).
FOLLOWED = ('plant', 'measurement_delay_steps', 'task', 'mode', 'duration_s', 'control_rate_hz',
            'disturbance', 'protocol')
#: Follow the episode together with ``disturbance``; NaN otherwise means the protocol's default.
#: (``motor_gains``: the quad3d rotors' gains, the oracle's truth, :meth:`Plant.oracle_truth`.)
DISTURBANCE_DETAIL = ('amplitude', 'period_s', 'slope', 'motor_gains')
#: Values of followed keys an announcement may not carry (an older simulator: the planar plant);
#: left to follow without an announcement, they take these values (no wait for one).
EPISODE_DEFAULTS = {'plant': 'planar', 'measurement_delay_steps': 0}
#: Followed parameters without which the node waits for the announcement.
WAIT_FOR = tuple(k for k in FOLLOWED if k not in EPISODE_DEFAULTS)

PARAMS = (
    ParamSpec('method', 'nominal', 'method: ' + ', '.join(METHODS), one_of(*METHODS)),
    ParamSpec('plant', '', 'vehicle: ' + ', '.join(PLANTS) + '; empty = the episode\'s',
              _or_follow(one_of(*PLANTS))),
    ParamSpec('measurement_delay_steps', -1, 'control steps by which the received state lags the '
              'truth; the state is predicted forward over them with the commands already sent; '
              '-1 = the episode\'s', _or_follow(_int_at_least(0))),
    ParamSpec('state_source', 'sensor', 'the state solved on: sensor (/t2s/state, the delay '
              'compensated here) or estimate (/t2s/estimate of the estimator node: the current '
              'state, no delay to compensate)', one_of('sensor', 'estimate')),
    ParamSpec('task', '', 'reference: ' + ', '.join(ALL_TASKS) + ' (the plant\'s); empty = the '
              'episode\'s', _or_follow(one_of(*ALL_TASKS))),
    ParamSpec('mode', '', 'lockstep (wait for due weight updates) or realtime (never wait); '
              'empty = the episode\'s', _or_follow(one_of('lockstep', 'realtime'))),
    ParamSpec('duration_s', NAN, 'episode length (s); states at or after it are not answered; '
              'NaN = the episode\'s', _or_follow(positive)),
    ParamSpec('control_rate_hz', NAN, 'rate of the states this node answers; NaN = the episode\'s',
              _or_follow(positive)),
    ParamSpec('horizon_steps', 20, 'MPC shooting intervals N', _int_at_least(1)),
    ParamSpec('horizon_s', 1.0, 'MPC prediction horizon t_p (s)', positive),
    ParamSpec('q_diag', '', 'MPC state weights, comma-separated in the plant\'s state order; '
              'empty = the plant\'s defaults', number_list),
    ParamSpec('r_diag', '', 'MPC input weights, comma-separated in the plant\'s input order; '
              'empty = the plant\'s defaults', number_list),
    ParamSpec('qp_solver', 'daqp', 'CasADi conic plugin of the condensed QP',
              one_of('daqp', 'qpoases', 'osqp', 'hpipm')),
    ParamSpec('init_iterations', 10, 'Gauss-Newton iterations of a cold start', _int_at_least(1)),
    ParamSpec('weight_timeout_s', 1.0, 'lockstep: longest wall-time wait for a due weight update',
              positive),
    ParamSpec('resolve_within_periods', 0.6, 'realtime: re-solve an answered state with weights '
              'that arrived after it only within this share of a control period after the state '
              'arrived; later, the new command would reach the simulator after its step is taken '
              '(a 3D step leaves the controller 18 of 20 ms) and only delay the next state',
              positive),
    ParamSpec('resync_after_s', 0.5, 'resynchronise on states rejected for their stamp order after '
              'this long without an admitted one (wall s; below the sim\'s command_timeout_s)',
              positive),
    ParamSpec('thrust_min_n', NAN, 'lower bound of each thrust (N) of the MPC model; NaN = the '
              'plant\'s', nan_or(non_negative)),
    ParamSpec('thrust_max_n', NAN, 'upper bound of each thrust (N) of the MPC model; NaN = the '
              'plant\'s', nan_or(positive)),
    ParamSpec('wait_output_subscribers', 0, 'take states only once each output topic (command, '
              'reference, diagnostics) has this many subscribers (lockstep start-up handshake)',
              non_negative),
    ParamSpec('disturbance', '', 'true disturbance (oracle only), one of the plant\'s (planar: '
              + ', '.join(DISTURBANCE_KINDS) + '); empty = the episode\'s (with its amplitude, '
              'period and slope)',
              _or_follow(one_of(*ALL_DISTURBANCES))),
    ParamSpec('protocol', '', 'true disturbance protocol (oracle only); empty = the episode\'s',
              _or_follow(one_of(*PROTOCOLS))),
    ParamSpec('amplitude', NAN, 'true amplitude (oracle, disturbance set); NaN = protocol default',
              nan_or(non_negative)),
    ParamSpec('period_s', NAN, 'true period (oracle, disturbance set); NaN = protocol default',
              nan_or(positive)),
    ParamSpec('slope', NAN, 'true slope (oracle, disturbance set); NaN = protocol default',
              nan_or(lambda v: None)),
    ParamSpec('publish_paths', True, 'publish the predicted trajectory and the reference over the '
              'horizon of every solve as nav_msgs/Path (for a viewer)'),
    # --- safety gate of learned updates and nominal fallback (t2s_controller.safety) ---
    ParamSpec('safety_gate', True, 'check every learned update on the latest samples before use '
              '(envelope, no worse than the weights in use) and fall back to the nominal model '
              'when the flight degrades', lambda v: None if isinstance(v, bool) else 'must be a bool'),
    ParamSpec('gate_max_linear_mps2', 29.41995, 'safety gate: largest linear-acceleration residual '
              'an update may predict on the latest samples (m/s^2; 3 g)', positive),
    ParamSpec('gate_max_angular_radps2', 500.0, 'safety gate: largest angular-acceleration '
              'residual an update may predict (rad/s^2)', positive),
    ParamSpec('gate_margin_mps2', 0.1, 'safety gate: an update may predict the latest samples worse '
              'than the weights in use by at most this RMS error (plus gate_margin_ratio of theirs)',
              non_negative),
    ParamSpec('gate_margin_ratio', 0.5, 'safety gate: relative part of that allowance',
              non_negative),
    ParamSpec('gate_window', 50, 'safety gate: latest transitions an update is judged on; also '
              'the shortest nominal fallback (control steps)', _int_at_least(1)),
    ParamSpec('gate_min_samples', 5, 'safety gate: below this many transitions only the envelope '
              'is checked', _int_at_least(1)),
    ParamSpec('gate_max_version_jump', 50, 'safety gate: while updates flow (one accepted within '
              'gate_window steps), reject a version more than this far ahead of the newest',
              _int_at_least(1)),
    ParamSpec('fallback_qp_failures', 3, 'failed solves in a row that switch to the nominal model',
              _int_at_least(1)),
    ParamSpec('fallback_error_growth_m', NAN, 'position error growth above the episode\'s smallest '
              'that switches to the nominal model (m); NaN = the plant\'s (planar 0.5, quad3d 0.1)',
              nan_or(positive)),
    ParamSpec('fallback_enabled', True, 'switch to the nominal model when the flight degrades; '
              'false = the learned method alone (degradations are counted and logged)',
              lambda v: None if isinstance(v, bool) else 'must be a bool'),
    *SCHEDULING_PARAMS,
    AUTOSTART,
)


def episode_params(p: dict, episode: dict) -> dict:
    """The controller's parameters ``p`` with the followed ones (:data:`FOLLOWED`, left '' / NaN)
    taken from the announced ``episode``.
    """
    out = dict(p)
    for key in FOLLOWED:
        if follows(p[key]):
            out[key] = episode.get(key, EPISODE_DEFAULTS.get(key))
    for key, value in EPISODE_DEFAULTS.items():   # no episode to follow: the default plant
        if follows(out[key]):
            out[key] = value
    if follows(p['disturbance']):
        out.update({key: episode.get(key) for key in DISTURBANCE_DETAIL})   # None: default
    if p['state_source'] == 'estimate':   # the estimate is of the current step
        out['measurement_delay_steps'] = 0
    return out
