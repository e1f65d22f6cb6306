"""Who can talk to the stack: a publisher on the same ROS domain but outside the stack's discovery
range is not heard.

The stack's nodes run with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and t2s_common's host-only
Fast DDS profile (UDP bound to the loopback interface, plus shared memory), both set by
t2s_tools.stack.processes.ros_env. Two network namespaces made here stand for two hosts, joined by
a veth pair with addresses of a private test range that exist only inside them (no traffic leaves
them; both are removed afterwards, also on failure). A listener in one namespace, a talker in the
other, same domain:

* unicast peers on both sides: heard (the path between the "hosts" works);
* the LOCALHOST range alone on the listener: still heard by a talker that sends its announcements
  to the listener's address (why the stack adds the profile);
* the stack's settings on the listener: not heard, from a talker aimed at it or one with the
  stack's settings.

On one host: a talker with the stack's settings is heard, one with discovery OFF is not.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid

import pytest

pytestmark = pytest.mark.nodes

#: Addresses of the veth pair (a private range; they exist only inside the test's namespaces).
ADDR_A, ADDR_B = '10.254.71.1', '10.254.71.2'
LISTEN_S = 12.0

LISTENER = '''
import sys, time, rclpy
from rclpy.node import Node
from std_msgs.msg import String
rclpy.init()
node = Node('range_listener')
got = []
node.create_subscription(String, '/t2s/range_probe', lambda m: got.append(m.data), 10)
end = time.monotonic() + float(sys.argv[1])
first = sys.argv[2:] == ['first']
while time.monotonic() < end and not (first and got):
    rclpy.spin_once(node, timeout_sec=0.05)
print(f'heard {len(got)}', flush=True)
'''

TALKER = '''
import select, sys, time, rclpy
from rclpy.node import Node
from std_msgs.msg import String
rclpy.init()
node = Node('range_talker')
pub = node.create_publisher(String, '/t2s/range_probe', 10)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end and not select.select([sys.stdin], [], [], 0)[0]:  # until stdin closes
    pub.publish(String(data='hello'))
    rclpy.spin_once(node, timeout_sec=0.1)
'''


def _env(domain: int, discovery: str, peers: str = '') -> dict[str, str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE=discovery,
               AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    for name in ('ROS_LOCALHOST_ONLY', 'FASTDDS_BUILTIN_TRANSPORTS', 'FASTRTPS_DEFAULT_PROFILES_FILE'):
        env.pop(name, None)
    if peers:
        env['ROS_STATIC_PEERS'] = peers
    else:
        env.pop('ROS_STATIC_PEERS', None)
    return env


def stack_env(domain: int) -> dict[str, str]:
    """The environment the stack's nodes get."""
    from t2s_tools.stack.processes import ros_env

    env = _env(domain, 'LOCALHOST')
    saved = {k: os.environ.pop(k, None) for k in ('FASTRTPS_DEFAULT_PROFILES_FILE',)}
    try:
        stack = ros_env(domain)
    finally:
        os.environ.update({k: v for k, v in saved.items() if v is not None})
    env.update({k: stack[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE',
                                      'FASTRTPS_DEFAULT_PROFILES_FILE')})
    return env


def heard(listener: tuple[list[str], dict], talker: tuple[list[str], dict],
          first: bool = False) -> int:
    """Run a listener and a talker (``(command prefix, environment)`` each) at once; the number
    of messages the listener heard in ``LISTEN_S`` (``first``: it stops at the first one, and the
    talker with it)."""
    return heard_together([(listener, talker)], first)[0]


def heard_together(pairs: list[tuple[tuple[list[str], dict], tuple[list[str], dict]]],
                   first: bool = False) -> list[int]:
    """:func:`heard` for several (listener, talker) pairs in the same ``LISTEN_S``: what each
    listener heard of all the talkers (one window for claims that every count is 0)."""
    listeners = [subprocess.Popen([*lst[0], sys.executable, '-c', LISTENER, str(LISTEN_S),
                                   *(['first'] if first else [])],
                                  env=lst[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True) for lst, _ in pairs]
    talkers = [subprocess.Popen([*tlk[0], sys.executable, '-c', TALKER, str(LISTEN_S)],
                                env=tlk[1], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL) for _, tlk in pairs]
    try:
        outs = [lp.communicate(timeout=LISTEN_S + 60)[0] for lp in listeners]
        for tp in talkers:
            tp.stdin.close()   # the talker ends its loop and exits normally
            tp.wait(timeout=30)
    finally:
        for p in (*listeners, *talkers):
            if p.poll() is None:
                p.kill()
                p.wait()
    counts = []
    for out in outs:
        lines = [ln for ln in out.splitlines() if ln.startswith('heard ')]
        assert lines, out
        counts.append(int(lines[-1].split()[1]))
    return counts


def _ip(*args: str) -> None:
    subprocess.run(['ip', *args], check=True, capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair: ``(exec prefix A, exec prefix B)``."""
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root')
    if shutil.which('ip') is None:
        pytest.skip('the ip tool (iproute2) is not installed')
    tag = uuid.uuid4().hex[:6]
    ns_a, ns_b = f't2s_a_{tag}', f't2s_b_{tag}'
    va, vb = f't2sa{tag}', f't2sb{tag}'
    made: list[str] = []
    try:
        try:
            _ip('netns', 'add', ns_a)
            made.append(ns_a)
            _ip('netns', 'add', ns_b)
            made.append(ns_b)
        except subprocess.CalledProcessError as exc:
            pytest.skip(f'ip netns is not available here: {exc.stderr.strip()}')
        _ip('link', 'add', va, 'netns', ns_a, 'type', 'veth', 'peer', 'name', vb, 'netns', ns_b)
        for ns, dev, addr in ((ns_a, va, ADDR_A), (ns_b, vb, ADDR_B)):
            _ip('-n', ns, 'addr', 'add', f'{addr}/24', 'dev', dev)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', dev, 'up')
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)
        yield ['ip', 'netns', 'exec', ns_a], ['ip', 'netns', 'exec', ns_b]
    finally:
        for ns in made:   # the veth pair goes with its namespaces
            subprocess.run(['ip', 'netns', 'del', ns], capture_output=True)


@pytest.fixture
def domain():
    from t2s_tools.stack.processes import private_domain

    with private_domain() as d:
        yield d


def test_a_talker_on_another_host_is_not_heard_by_the_stack(two_hosts, domain):
    host_a, host_b = two_hosts
    aimed = (host_b, _env(domain, 'SUBNET', ADDR_A))   # sends its announcements to host A
    assert heard((host_a, _env(domain, 'SUBNET', ADDR_B)), aimed, first=True) > 0
    assert heard((host_a, _env(domain, 'LOCALHOST')), aimed, first=True) > 0
    # Neither a talker aimed at the stack nor one with the stack's settings is heard by it.
    assert heard_together([((host_a, stack_env(domain)), aimed),
                           ((host_a, stack_env(domain)), (host_b, stack_env(domain)))]) == [0, 0]


def test_on_one_host_the_stack_hears_its_own_but_not_discovery_off(domain):
    assert heard(([], stack_env(domain)), ([], stack_env(domain)), first=True) > 0
    assert heard(([], stack_env(domain)), ([], _env(domain, 'OFF'))) == 0
