"""The stack's streams keep the history their QoS asks for, and Fast DDS's own warnings can be seen.

A reliable KEEP_LAST writer drops its oldest unacknowledged sample once ``depth`` are pending, so
the stream depth (:data:`t2s_common.ros.qos.STREAM_DEPTH`, 5,000) is how far a lagging reader may
fall behind without a loss. Fast DDS caps a history at its resource limit of samples per instance
(400 by default) and says so only in a warning; the stack's profiles
(``config/fastdds_host_only.xml``, ``config/fastdds_recorder.xml``) raise the limit. A process with
``T2S_FASTDDS_LOG=warning`` (Fast DDS's warnings in its output) creates a stream writer and reader
under each profile: Fast DDS must warn of nothing but what the test expects.

Every process spawned here runs on a private ROS domain.
"""
from __future__ import annotations

import re
import subprocess
import sys

import pytest

from t2s_common.ros.qos import FASTDDS_LOG_ENV, PROFILES_ENV, RECORDER_PROFILE, profile_path
from t2s_tools.stack.processes import private_domain, ros_env

#: What a participant logs when the port number it tries is one a stack keeps reserved
#: (:class:`t2s_tools.stack.processes.DeadPorts` holds the lock file of a dead participant's port
#: whose segment is gone; Fast DDS then fails to lock it as it creates the port, logs this error and
#: takes the next number). Any stack on the host may hold one, so any participant may log it.
RESERVED_PORT = re.compile(r'Failed init_port fastrtps_port\d+: open_and_lock_file failed')

SCRIPT = r'''
import rclpy
from std_msgs.msg import String
from t2s_common.ros.qos import BUFFERED, STREAM, apply_fastdds_log_level
print('log level', apply_fastdds_log_level(), flush=True)
rclpy.init()
node = rclpy.create_node('t2s_history_check')
node.create_publisher(String, 't2s_history', STREAM)
node.create_subscription(String, 't2s_history', lambda m: None, BUFFERED)
rclpy.spin_once(node, timeout_sec=0.5)
node.destroy_node()
rclpy.shutdown()
'''


@pytest.mark.nodes
@pytest.mark.parametrize('profile', [None, RECORDER_PROFILE])
def test_stream_histories_are_not_capped_by_a_resource_limit(profile):
    with private_domain() as domain:
        env = {**ros_env(domain), FASTDDS_LOG_ENV: 'warning'}
        if profile is not None:
            env[PROFILES_ENV] = profile_path(profile)
        out = subprocess.run([sys.executable, '-c', SCRIPT], env=env, capture_output=True,
                             text=True, timeout=60)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-3000:]
    # Fast DDS logs to stderr: a tool's stdout (run_stack.py --json) carries only its own lines
    assert out.stdout.splitlines() == ['log level warning'], out.stdout[-3000:]
    assert 'log level warning' in text
    # a profile Fast DDS cannot parse is dropped whole, with an XMLPARSER error; the one error
    # line expected is a port number another stack keeps reserved (RESERVED_PORT)
    assert not [ln for ln in text.splitlines() if 'Error]' in ln and not RESERVED_PORT.search(ln)], \
        text[-3000:]
    warnings = [ln for ln in text.splitlines() if 'Warning]' in ln]
    # The one warning the profiles keep: Fast DDS 2.14 announces the end of interfaceWhiteList.
    unexpected = [ln for ln in warnings if 'interfaceWhiteList' not in ln
                  and 'unmatching on ~WriterProxy' not in ln]
    assert unexpected == [], '\n'.join(unexpected)
    assert not any('max_samples_per_instance' in ln for ln in warnings)


def test_stale_shared_memory_files_go_and_held_ones_stay(tmp_path):
    """:func:`clean_stale_shm` removes a segment or port whose lock file no process holds or that
    has none (with its lock and mutex), and leaves a held one and a new one.
    """
    import fcntl

    from t2s_tools.stack.processes import clean_stale_shm

    for name in ('fastrtps_dead', 'fastrtps_port7411', 'fastrtps_live', 'fastrtps_port7000'):
        (tmp_path / name).write_bytes(b'x')
    for name in ('fastrtps_dead', 'fastrtps_port7411', 'fastrtps_live'):
        (tmp_path / f'{name}_el').touch()
    (tmp_path / 'sem.fastrtps_port7411_mutex').touch()
    with open(tmp_path / 'fastrtps_live_el', 'rb') as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        assert clean_stale_shm(tmp_path, min_age_s=0.0) == [
            'fastrtps_dead', 'fastrtps_port7000', 'fastrtps_port7411']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['fastrtps_live', 'fastrtps_live_el']
    (tmp_path / 'fastrtps_new').touch()
    (tmp_path / 'fastrtps_new_el').touch()
    assert clean_stale_shm(tmp_path) == []   # files of this second: a process creating them


def test_dead_ports_are_reserved_until_they_expire(tmp_path):
    """:class:`DeadPorts` holds the lock of every port without a live owner (not one a live
    participant holds, not one readers share), so a new participant takes another port number and
    :func:`clean_stale_shm` leaves the port alone; it gives them back when the time is up.
    """
    import fcntl

    from t2s_tools.stack.processes import DeadPorts, clean_stale_shm

    for name in ('fastrtps_port7411', 'fastrtps_port7413', 'fastrtps_port7000'):
        (tmp_path / name).write_bytes(b'x')
        (tmp_path / f'{name}_el').touch()
    (tmp_path / 'fastrtps_port7000_sl').touch()
    with open(tmp_path / 'fastrtps_port7413_el', 'rb') as live:
        fcntl.flock(live, fcntl.LOCK_EX)
        ports = DeadPorts(tmp_path, hold_s=3600.0)
        assert ports.reserve() == ['fastrtps_port7411']
        assert ports.reserve() == [] and ports.held == ['fastrtps_port7411']
        with open(tmp_path / 'fastrtps_port7411_el', 'rb') as other:   # as a new participant
            with pytest.raises(OSError):
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert 'fastrtps_port7411' not in clean_stale_shm(tmp_path, min_age_s=0.0)
        ports.release()
        assert ports.held == []
        expiring = DeadPorts(tmp_path, hold_s=0.0)
        assert expiring.reserve() == ['fastrtps_port7411']
        assert expiring.reserve() == ['fastrtps_port7411']   # expired, and taken again
        expiring.release()
    assert clean_stale_shm(tmp_path, min_age_s=0.0) == ['fastrtps_port7411', 'fastrtps_port7413']


def _port(domain: int, offset: int = 11) -> str:
    from t2s_tools.stack.processes import DOMAIN_GAIN, PORT_BASE

    return f'fastrtps_port{PORT_BASE + DOMAIN_GAIN * domain + offset}'


def test_a_stack_cleans_and_reserves_only_its_own_domains_ports(tmp_path):
    """Another stack's dead port is that stack's to hold while its writers let go: cleaning and
    reserving by domain leave it alone; a participant's segment and the host-wide ports (no
    domain) are any stack's.
    """
    from t2s_tools.stack.processes import DeadPorts, clean_stale_shm, in_domain

    mine, other, last = _port(3), _port(4), _port(3, 249)
    for name in (mine, other, last, 'fastrtps_0f1e2d3c', 'fastrtps_port7002'):
        (tmp_path / name).write_bytes(b'x')
        (tmp_path / f'{name}_el').touch()
    assert in_domain(last, 3) and not in_domain(_port(3, 250), 3) and in_domain(other, None)
    ports = DeadPorts(tmp_path, hold_s=3600.0, domain_id=4)
    assert ports.reserve() == ['fastrtps_port7002', other]   # host-wide numbers: any stack's
    ports.release()
    ports = DeadPorts(tmp_path, hold_s=3600.0, domain_id=4)
    (tmp_path / 'fastrtps_port7002_sl').touch()   # shared by readers: nobody's to reserve
    assert ports.reserve() == [other]
    assert clean_stale_shm(tmp_path, min_age_s=0.0, domain_id=3) == sorted(
        ['fastrtps_0f1e2d3c', last, mine])
    assert clean_stale_shm(tmp_path, min_age_s=0.0, domain_id=4) == []   # reserved by its stack
    ports.release()
    assert clean_stale_shm(tmp_path, min_age_s=0.0) == [other]


def test_taking_a_domain_removes_the_ports_its_dead_participants_left(tmp_path, monkeypatch):
    """A killed participant's port would be reset by the next participant of the domain with a
    Fast DDS warning ("Port N Zombie"): :func:`private_domain` removes it when it takes the domain,
    and leaves another domain's and a held one.
    """
    import fcntl

    from t2s_tools.stack import processes

    monkeypatch.setattr(processes, 'SHM_DIR', tmp_path)
    monkeypatch.setattr(processes, '_LOCK_DIR', tmp_path / 'locks')
    dead, held, other = _port(7), _port(7, 13), _port(8)
    for name in (dead, held, other):
        (tmp_path / name).write_bytes(b'x')
        (tmp_path / f'{name}_el').touch()
    with open(tmp_path / f'{held}_el', 'rb') as live:
        fcntl.flock(live, fcntl.LOCK_EX)
        with processes.private_domain(7) as domain:
            assert domain == 7
            assert not (tmp_path / dead).exists()
            assert (tmp_path / held).exists() and (tmp_path / other).exists()
