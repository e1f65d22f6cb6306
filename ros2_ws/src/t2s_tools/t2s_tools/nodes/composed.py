"""The stack's nodes in one process: a component container in the ROS 2 sense ("composition").

``python scripts/composed.py --nodes controller,learner,sim --ros-args --params-file ...``

Each node is the same class as in its own process, with its own name, parameters (from
``--params-file`` files keyed by node name: ``sim_node``, ``controller_node``, ``learner_node``)
and topics; they share one rclpy context, one DDS participant and one events executor. Messages
between them are delivered inside the process (Fast DDS intra-process delivery), so a lockstep step
costs no process wake-ups between simulator, controller and learner; the monitor and the recorder
still receive everything over DDS. The callbacks run one at a time, so the learner's updates and
the MPC never overlap - which lockstep mode (Algorithm 1) serialises anyway. Realtime mode wants
the opposite (the learner on another CPU): run the nodes as separate processes there.

Each node is a lifecycle node with its own services; with ``autostart`` (default) each configures
and activates itself. ``run_stack.py --composed`` starts the stack this way with ``autostart:=false``
and drives the nodes' transitions (one episode or a ``--seeds`` batch, lockstep or realtime).
"""
from __future__ import annotations

import importlib
import sys

from t2s_common.ros.node_main import run_node

#: Node name -> (module, class) of the nodes a composed process can host, in start order.
NODES = {
    'controller': ('t2s_controller.controller_node', 'ControllerNode'),
    'learner': ('t2s_learner.learner_node', 'LearnerNode'),
    'estimator': ('t2s_controller.estimator_node', 'EstimatorNode'),
    'sim': ('t2s_sim.sim_node', 'SimNode'),
}


def split_nodes_flag(args: list[str]) -> tuple[list[str], list[str]]:
    """``(args without --nodes X, node names)``; the flag must come before ``--ros-args``."""
    args = list(args)
    cut = args.index('--ros-args') if '--ros-args' in args else len(args)
    head, tail = args[:cut], args[cut:]
    names = list(NODES)
    if '--nodes' in head:
        i = head.index('--nodes')
        if i + 1 >= len(head):
            raise ValueError('--nodes needs a comma-separated list')
        names = [n for n in head[i + 1].split(',') if n]
        del head[i:i + 2]
    unknown = [n for n in names if n not in NODES]
    if unknown or not names:
        raise ValueError(f'--nodes: unknown node(s) {unknown}; expected some of {", ".join(NODES)}')
    return head + tail, [n for n in NODES if n in names]


def main(argv: list[str] | None = None) -> int:
    """Entry point: build the chosen nodes in one process and spin them on one executor."""
    argv = sys.argv if argv is None else argv
    try:
        args, names = split_nodes_flag(argv)
    except ValueError as exc:
        print(f'composed: {exc}', file=sys.stderr)
        return 2
    factories = [getattr(importlib.import_module(module), cls)
                 for module, cls in (NODES[name] for name in names)]
    return run_node(factories, args)


if __name__ == '__main__':
    raise SystemExit(main())
