"""The learner node's parameters: the table (a default, a description and a check for each),
importable without torch (``run_stack.py`` checks its arguments against it before it starts any
node).
"""
from __future__ import annotations

from t2s_common.core.methods import LEARNED_METHODS
from t2s_common.plants import PLANTS
from t2s_common.ros.managed import AUTOSTART, follows
from t2s_common.ros.params import ParamSpec, non_negative, one_of, positive
from t2s_common.ros.scheduling import SCHEDULING_PARAMS
from t2s_learner.pairing import STATE_SOURCES

NAN = float('nan')
LEARNED = LEARNED_METHODS

PARAMS = (
    ParamSpec('method', 't2s', 'learned method: ' + ', '.join(LEARNED), one_of(*LEARNED)),
    ParamSpec('plant', '', 'vehicle: ' + ', '.join(PLANTS) + '; \'\' = the episode\'s',
              one_of('', *PLANTS)),
    ParamSpec('measurement_delay_steps', -1, 'control steps by which the received states lag the '
              'truth (the learner pairs them with the command applied that many steps earlier); '
              '-1 = the episode\'s', lambda v: None if v == -1 else non_negative(v)),
    ParamSpec('state_source', 'sensor', 'the states the samples pair: sensor (/t2s/state, with the '
              'command applied the measurement delay earlier) or estimate (/t2s/estimate of the '
              'estimator node: the current state, with the command applied over its step)',
              one_of(*STATE_SOURCES)),
    ParamSpec('seed', -1, 'seed of the network initialisation and batch sampling; -1 = the '
              'episode\'s', lambda v: None if v == -1 else non_negative(v)),
    ParamSpec('control_rate_hz', NAN, 'rate of states and commands (finite-difference step); '
              'NaN = the episode\'s', lambda v: None if follows(v) else positive(v)),
    ParamSpec('buffer_capacity', 5000, 'samples kept (the latest)', positive),
    ParamSpec('torch_threads', 1, 'torch intra-op threads', positive),
    ParamSpec('jacobian_penalty', NAN, 'weight of the penalty on the residual\'s state Jacobian '
              '|dr/dx|^2 in every update\'s loss (0 = none); NaN = the method\'s',
              lambda v: None if follows(v) else non_negative(v)),
    ParamSpec('input_jacobian_penalty', NAN, 'weight of the penalty on the residual\'s input '
              'Jacobian |dr/du|^2 in every update\'s loss (0 = none); NaN = the method\'s',
              lambda v: None if follows(v) else non_negative(v)),
    ParamSpec('wait_output_subscribers', 0, 'take states only once each output topic (weights, '
              'diagnostics) has this many subscribers (lockstep start-up handshake)', non_negative),
    ParamSpec('gap_timeout_s', 0.5, 'skip an incomplete sample after this long (wall s) once a '
              'later one is complete', positive),
    ParamSpec('version_offset', 0, 'added to every published version (a restarted learner starts '
              'above the versions already in use)', non_negative),
    *SCHEDULING_PARAMS,
    AUTOSTART,
)
