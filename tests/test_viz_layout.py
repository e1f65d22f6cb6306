"""The shipped Foxglove/Lichtblick layout (docs/foxglove/t2s.json) and the markers node's config.

Every panel of the layout tree is configured, every topic it shows is one the stack publishes, and
every plotted message path walks real fields of that topic's message definition (the schema text
the recorder and the live bridge send).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import yaml

from t2s_common.core import topics
from t2s_tools.bag.msgdefs import PRIMITIVE_TYPES, field_base_type, msg_text, split_type_name
from t2s_tools.nodes import viz_node

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / 'docs' / 'foxglove' / 't2s.json'
#: Message type of every topic the layout may show.
TOPIC_TYPES = {
    topics.STATE: 'nav_msgs/msg/Odometry', topics.CMD: 'sensor_msgs/msg/JointState',
    topics.APPLIED_CMD: 'sensor_msgs/msg/JointState',
    topics.DISTURBANCE: 'geometry_msgs/msg/Vector3Stamped',
    topics.REFERENCE: 'geometry_msgs/msg/PointStamped',
    topics.MPC_DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    topics.LEARNER_DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    topics.PREDICTED_PATH: 'nav_msgs/msg/Path', topics.REFERENCE_PATH: 'nav_msgs/msg/Path',
    topics.VEHICLE_MARKERS: 'visualization_msgs/msg/MarkerArray',
    topics.WIND_MARKER: 'visualization_msgs/msg/Marker',
    topics.TRACKING_ERROR: 'geometry_msgs/msg/Vector3Stamped',
}


def load_layout() -> dict:
    return json.loads(LAYOUT.read_text())


def panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return panel_ids(node['first']) + panel_ids(node['second'])


def fields(type_name: str) -> dict[str, str]:
    """``{field: type}`` of a message type (``pkg/Type`` for nested, arrays keep ``[]``)."""
    pkg, _ = split_type_name(type_name)
    out = {}
    for raw in msg_text(type_name).splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line or '=' in line.split()[-1] or len(line.split()) < 2:
            continue
        kind, name = line.split()[:2]
        if '=' in name:
            continue  # a constant
        base = field_base_type(kind)
        if base not in PRIMITIVE_TYPES and '/' not in base:
            kind = kind.replace(base, f'{pkg}/{base}', 1)
        out[name] = kind
    return out


def walk(type_name: str, path: str) -> str:
    """Follow a Foxglove message path's field chain; returns the final field's type.

    ``a.b[0].c[:]{key=="x"}.d``: an index or slice steps into an array's element type, a filter
    keeps it.
    """
    current = type_name
    for part in re.findall(r'\.([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\]]*\]|\{[^}]*\})*)', path):
        name, suffix = part
        kinds = fields(current)
        assert name in kinds, f'{path}: {current} has no field {name!r} ({sorted(kinds)})'
        kind = kinds[name]
        if '[' in suffix:
            assert kind.endswith(']'), f'{path}: {name} is not an array'
            kind = kind.split('[', 1)[0]
        current = kind
    return current


def test_every_panel_is_laid_out_and_configured():
    layout = load_layout()
    ids = panel_ids(layout['layout'])
    assert sorted(ids) == sorted(layout['configById'])
    kinds = {i.split('!')[0] for i in ids}
    assert {'3D', 'Plot'} <= kinds


def test_3d_panel_shows_the_viewer_topics():
    three_d = [c for i, c in load_layout()['configById'].items() if i.startswith('3D!')]
    assert len(three_d) == 1
    shown = {t for t, s in three_d[0]['topics'].items() if s.get('visible')}
    assert {topics.PREDICTED_PATH, topics.REFERENCE_PATH, topics.VEHICLE_MARKERS,
            topics.WIND_MARKER} <= shown
    assert set(three_d[0]['topics']) <= set(TOPIC_TYPES)
    assert three_d[0]['followTf'] == topics.WORLD_FRAME


def test_plot_paths_name_real_fields():
    plots = {i: c for i, c in load_layout()['configById'].items() if i.startswith('Plot!')}
    plotted = set()
    for panel, config in plots.items():
        assert config['paths'], panel
        for series in config['paths']:
            value = series['value']
            topic = value.split('.', 1)[0]
            assert topic in TOPIC_TYPES, f'{panel}: {topic} is not a stack topic'
            # the viewer's clock (sim time in lockstep, wall time in realtime), live and from a log
            assert series['timestampMethod'] == 'receiveTime'
            final = walk(TOPIC_TYPES[topic], value[len(topic):])
            assert final in PRIMITIVE_TYPES, f'{value} ends on {final}, not a value'
            plotted.add(topic)
    # position error, thrusts, weight versions and solve times, learner losses
    assert {topics.TRACKING_ERROR, topics.APPLIED_CMD, topics.MPC_DIAGNOSTICS,
            topics.LEARNER_DIAGNOSTICS} <= plotted


def test_walk_refuses_a_wrong_field():
    with pytest.raises(AssertionError):
        walk('nav_msgs/msg/Odometry', '.pose.pose.position.w')
    assert walk('nav_msgs/msg/Path', '.poses[0].pose.orientation.w') == 'float64'


def test_viz_node_config_matches_its_table():
    path = REPO / 'ros2_ws' / 'src' / 't2s_tools' / 'config' / 'viz_node.yaml'
    values = yaml.safe_load(path.read_text())['viz_node']['ros__parameters']
    assert list(values) == [s.name for s in viz_node.PARAMS]
    for spec in viz_node.PARAMS:
        got = values[spec.name]
        assert got == spec.default or (isinstance(got, float) and math.isnan(got)
                                       and math.isnan(spec.default))
