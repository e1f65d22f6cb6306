#!/usr/bin/env python3
"""Write each node's ``config/<node>.yaml`` from its PARAMS table (defaults + descriptions).

Run after adding or changing a parameter; tests/test_node_config.py checks the files match.
"""
from __future__ import annotations

import math
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_common.core.config import config_dir  # noqa: E402

NODES = (('t2s_sim', 'sim_node'), ('t2s_controller', 'controller_node'), ('t2s_controller', 'estimator_node'),
         ('t2s_learner', 'learner_node'), ('t2s_tools', 'viz_node'))
#: Nodes whose PARAMS table is not in the node's own module: node -> the table's module.
TABLES = {'controller_node': 'controller_node_params'}


def _fmt(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return '.nan' if math.isnan(value) else repr(value)
    if isinstance(value, str):
        return repr(value)
    return str(value)


def main() -> int:
    for pkg, node in NODES:
        table = TABLES.get(node, node)
        module = __import__(f'{pkg}.nodes.{table}' if pkg == 't2s_tools' else f'{pkg}.{table}',
                            fromlist=['PARAMS'])
        lines = [f'# Parameters of {node} (defaults; override with --ros-args -p name:=value).',
                 f'# Generated from PARAMS in {pkg}/{table}.py by scripts/update_node_configs.py.',
                 f'{node}:', '  ros__parameters:']
        for spec in module.PARAMS:
            lines += [f'    # {spec.description}', f'    {spec.name}: {_fmt(spec.default)}']
        path = config_dir(pkg, module.__file__) / f'{node}.yaml'
        path.write_text('\n'.join(lines) + '\n')
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
