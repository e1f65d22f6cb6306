"""CPU pinning and SCHED_FIFO of node processes (t2s_common.ros.scheduling, realtime mode).

Each case runs in a child process: pinning the test process itself would slow the rest of the suite.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from t2s_common.ros.params import ParameterError, validate
from t2s_common.ros.scheduling import SCHEDULING_PARAMS, cpus_of_mask

CHILD = textwrap.dedent('''
    import json, os, resource, sys, threading, time
    import numpy as np
    from t2s_common.ros.scheduling import apply_scheduling, proc_threads_scheduling
    stop = threading.Event()
    before = threading.Thread(target=stop.wait)  # a thread that exists before (like DDS's)
    before.start()
    logs = []
    state = apply_scheduling(json.loads(sys.argv[1]), lambda level, text: logs.append([level, text]))
    after = []
    t = threading.Thread(target=lambda: after.append((sorted(os.sched_getaffinity(0)),
                                                      os.sched_getscheduler(0),
                                                      os.getpriority(os.PRIO_PROCESS, 0))))
    t.start(); t.join()  # a thread started later inherits
    threads = [(sorted(c), p) for _, c, p in proc_threads_scheduling(os.getpid())]
    nices = [os.getpriority(os.PRIO_PROCESS, tid) for tid, _, _ in proc_threads_scheduling(os.getpid())]
    stop.set()
    locked_kb = [int(line.split()[1]) for line in open('/proc/self/status') if line.startswith('VmLck')]
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    np.linalg.solve(np.eye(3), np.ones(3))   # the first linear algebra of an episode
    solve_faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    print(json.dumps({'state': state, 'logs': logs, 'threads': threads, 'after': after[0][:2],
                      'after_nice': after[0][2], 'nices': nices, 'locked_kb': locked_kb[0],
                      'solve_faults': solve_faults}))
''')


def _child(values: dict) -> dict:
    out = subprocess.run([sys.executable, '-c', CHILD, json.dumps(values)], capture_output=True,
                         text=True, timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cpu_mask_is_a_taskset_mask():
    assert cpus_of_mask(0) == set()
    assert cpus_of_mask(1) == {0}
    assert cpus_of_mask(2) == {1}
    assert cpus_of_mask(0b1011) == {0, 1, 3}
    with pytest.raises(ValueError):
        cpus_of_mask(-1)


def test_parameters_are_checked():
    good = {'cpu_mask': 3, 'realtime_priority': 50, 'nice': -10}
    validate(SCHEDULING_PARAMS, good)
    for bad in ({**good, 'cpu_mask': -2}, {**good, 'realtime_priority': 100},
                {**good, 'realtime_priority': -1}, {**good, 'nice': -21}, {**good, 'nice': 20}):
        with pytest.raises(ParameterError):
            validate(SCHEDULING_PARAMS, bad)


@pytest.mark.nodes
@pytest.mark.wallclock
def test_defaults_change_nothing():
    out = _child({'cpu_mask': 0, 'realtime_priority': 0})
    assert out['state'] == {'cpus': None, 'policy': 'other', 'priority': 0, 'nice': 0,
                            'memory_locked': False}
    assert out['logs'] == [] and out['locked_kb'] == 0
    assert all(policy == os.SCHED_OTHER for _, policy in out['threads'])


@pytest.mark.nodes
@pytest.mark.wallclock
def test_pinning_applies_to_every_thread_and_is_inherited():
    cpu = min(os.sched_getaffinity(0))
    out = _child({'cpu_mask': 1 << cpu, 'realtime_priority': 0})
    assert out['state']['cpus'] == [cpu]
    assert len(out['threads']) >= 2
    assert all(cpus == [cpu] for cpus, _ in out['threads'])
    assert out['after'][0] == [cpu]
    assert out['logs'][-1][0] == 'info' and f'CPUs [{cpu}]' in out['logs'][-1][1]


@pytest.mark.nodes
@pytest.mark.wallclock
def test_unavailable_cpu_is_a_warning_not_a_failure():
    out = _child({'cpu_mask': 1 << 63, 'realtime_priority': 0})
    assert out['state']['cpus'] is None
    assert out['logs'][0][0] == 'warning' and 'not applied' in out['logs'][0][1]
    assert all(len(cpus) == len(os.sched_getaffinity(0)) for cpus, _ in out['threads'])


@pytest.mark.nodes
@pytest.mark.wallclock
def test_realtime_priority_is_fifo_on_the_calling_thread_or_a_warning():
    out = _child({'cpu_mask': 0, 'realtime_priority': 1})
    if out['state']['policy'] == 'fifo':  # permitted here (root or CAP_SYS_NICE)
        policies = sorted(policy for _, policy in out['threads'])
        # the main thread, and the one it started afterwards; the thread from before keeps its own
        assert policies.count(os.SCHED_FIFO) == 1 + (len(policies) == 3)
        assert os.SCHED_OTHER in policies
        assert out['after'][1] == os.SCHED_FIFO
    else:
        assert out['logs'][0][0] == 'warning' and 'not applied' in out['logs'][0][1]
        assert all(policy == os.SCHED_OTHER for _, policy in out['threads'])


@pytest.mark.nodes
@pytest.mark.wallclock
def test_nice_applies_to_every_thread_and_is_inherited_or_warns():
    out = _child({'cpu_mask': 0, 'realtime_priority': 0, 'nice': -5})
    if out['state']['nice'] == -5:   # permitted here (root or CAP_SYS_NICE)
        assert len(out['threads']) >= 2
        assert all(nice == -5 for nice in out['nices'])      # the thread from before too
        assert out['after_nice'] == -5                       # and one started afterwards
        assert all(policy == os.SCHED_OTHER for _, policy in out['threads'])
        assert 'nice -5' in out['logs'][-1][1]
    else:
        assert out['logs'][0][0] == 'warning' and 'nice -5 not applied' in out['logs'][0][1]
        assert all(nice == out['nices'][0] for nice in out['nices'])


@pytest.mark.nodes
@pytest.mark.wallclock
def test_lock_memory_locks_the_pages_or_warns():
    out = _child({'cpu_mask': 0, 'realtime_priority': 0, 'lock_memory': True})
    if out['state']['memory_locked']:
        assert out['locked_kb'] > 1000  # the interpreter and its libraries at least
        assert 'memory locked' in out['logs'][-1][1]
        # the BLAS/LAPACK workspace was faulted in with the lock (8,192 page faults otherwise,
        # 64-89 ms), not by the episode's first solve
        assert out['solve_faults'] < 100, out['solve_faults']
    else:
        assert out['logs'][0][0] == 'warning' and 'lock_memory' in out['logs'][0][1]
        assert out['locked_kb'] == 0


HANDOVER = textwrap.dedent('''
    import json, os, sys, time
    from t2s_common.ros.scheduling import apply_scheduling, hand_over
    # a peer at the same SCHED_FIFO priority on the same CPU, blocked on a pipe (as a receive
    # thread on its port); this process wakes it, then works on for 50 ms
    wake_r, wake_w = os.pipe()
    back_r, back_w = os.pipe()
    values = {'cpu_mask': 1, 'realtime_priority': 10}
    if os.fork() == 0:
        apply_scheduling(values, lambda *_: None)
        os.read(wake_r, 1)
        os.write(back_w, str(time.monotonic_ns()).encode())
        os._exit(0)
    state = apply_scheduling(values, lambda *_: None)
    time.sleep(0.2)   # the peer is blocked in read
    t0 = time.monotonic_ns()
    os.write(wake_w, b'x')
    if sys.argv[1] == 'yield':
        hand_over(state)
    while time.monotonic_ns() - t0 < 50_000_000:
        pass
    ran = int(os.read(back_r, 64))
    os.wait()
    print(json.dumps({'policy': state['policy'], 'peer_ms': (ran - t0) * 1e-6}))
''')


@pytest.mark.nodes
@pytest.mark.wallclock
@pytest.mark.parametrize('mode', ['yield', 'no-yield'])
def test_hand_over_lets_an_equal_fifo_peer_run_first(mode):
    out = subprocess.run([sys.executable, '-c', HANDOVER, mode], capture_output=True, text=True,
                         timeout=60, check=True)
    res = json.loads(out.stdout)
    if res['policy'] != 'fifo':
        pytest.skip('SCHED_FIFO is not permitted here')
    if mode == 'yield':
        assert res['peer_ms'] < 25.0, res    # it ran at once, not after the 50 ms of work
    else:
        assert res['peer_ms'] >= 50.0, res   # FIFO: the peer waits until the writer blocks


def test_hand_over_does_nothing_without_fifo(monkeypatch):
    from t2s_common.ros import scheduling

    calls = []
    monkeypatch.setattr(scheduling.os, 'sched_yield', lambda: calls.append(1))
    scheduling.hand_over({'policy': 'other', 'priority': 0})
    scheduling.hand_over({})
    assert calls == []
    scheduling.hand_over({'policy': 'fifo', 'priority': 49})
    assert calls == [1]
