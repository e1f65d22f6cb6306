"""Lifecycle: one set of node processes runs many episodes, driven through the standard services.

* ``run_stack.py --seeds``: a batch gives bit-identical ē and update counts to the same seeds run
  alone (the reference loop; the last seed also through the nodes; t2s and nominal); each
  episode's MCAP is complete and holds only its own episode.
* A node killed mid-batch: run_stack reports the lost episodes, exits non-zero and leaves no process.
* A configure transition with a bad parameter fails, the node stays unconfigured and says why;
  parameters change only while unconfigured; a good value then configures.
* The episode is described once: a simulator given a longer episode than the controller's and
  learner's old default is followed to its end (every step answered).

Every process spawned here runs on a private ROS domain and is stopped in ``finally``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from fault_support import Watch
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter

from t2s_tools.stack.processes import SCRIPTS

pytestmark = pytest.mark.nodes

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def _read_line(proc: subprocess.Popen, timeout_s: float = 60.0) -> dict:
    """The next stdout line of ``proc`` as JSON (fails on EOF)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            pytest.fail(f'no line within {timeout_s} s')
        line = proc.stdout.readline()
    finally:
        sel.close()
    assert line, 'stdout closed'
    return json.loads(line)


# --------------------------------------------------------------------------- run_stack batches
def _run_stack(args: list[str], timeout_s: float = 600.0,
               env: dict[str, str] | None = None) -> tuple[int, list[dict], str]:
    proc = subprocess.run([PY, str(SCRIPTS / 'run_stack.py'), *args, '--json'],
                          capture_output=True, text=True, timeout=timeout_s,
                          env=dict(os.environ, AMENT_PREFIX_PATH=os.environ.get(
                              'AMENT_PREFIX_PATH', sys.prefix), **(env or {})))
    lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith('{')]
    return proc.returncode, lines, proc.stderr


KEYS = ('mean_error', 'monitor_mean_error', 'steps', 'fast_updates', 'slow_updates', 'reason')


@pytest.mark.parametrize('method,duration_s', [('t2s', 3.0), ('nominal', 1.0)])
def test_batch_is_bit_identical_to_single_runs(tmp_path, method, duration_s):
    """The key property: episodes on reused processes are exactly the episodes run alone.

    Every episode of the batch is the ROS-free reference loop's episode of its seed, which is what
    a stack run alone flies (``test_stack_integration.py``); the last one, after two episodes on
    the same processes, is also run alone through the nodes and compared on every count.
    """
    from reference_support import reference_episode

    from t2s_tools.bag.reader import episode_from_log, topic_infos

    seeds = (42, 43, 44)
    common = ['--method', method, '--task', 'stabilization', '--disturbance', 'periodic',
              '--duration', str(duration_s)]
    bdir = tmp_path / 'batch'
    status, batch, err = _run_stack([*common, '--seeds', ','.join(map(str, seeds)),
                                     '--record', str(bdir / 'batch-{seed}.mcap'),
                                     '--log-dir', str(bdir / 'logs')])
    assert status == 0, err[-3000:]
    assert [b['seed'] for b in batch] == list(seeds)
    assert [b['episode_index'] for b in batch] == [0, 1, 2]
    n = int(round(duration_s * 50))
    for seed, b in zip(seeds, batch):
        alone = reference_episode(method, seed, duration_s)
        assert b['mean_error'] == alone.mean_error, (seed, b['mean_error'], alone.mean_error)
        assert (b['fast_updates'], b['slow_updates']) == (alone.updates['fast'],
                                                          alone.updates['slow']), seed
        assert b['steps'] == n and b['reason'] == 'duration_reached'
        # Each batch log is complete and holds only its own episode.
        log = Path(b['log'])
        assert log == bdir / f'batch-{seed}.mcap'
        episode = episode_from_log(log)
        assert episode.n_steps == n and episode.mean_error == b['mean_error']
        counts = {name: info.message_count for name, info in topic_infos(log).items()}
        # On a loaded machine the simulator may re-send a waiting state (resend_period_s) and
        # the controller answer it again from its cache: more messages, never other steps.
        assert counts['/t2s/state'] >= n + 1 and counts['/t2s/cmd'] >= n
        assert counts['/clock'] >= n + 1 and counts['/t2s/reference'] >= n
        assert list(episode.stamps_ns) == [k * 20_000_000 for k in range(n + 1)]
    rc, single, err = _run_stack([*common, '--seed', str(seeds[-1]),
                                  '--record', str(tmp_path / 'single.mcap'),
                                  '--log-dir', str(tmp_path / 'single')])
    assert rc == 0, err[-3000:]
    assert len(single) == 1 and 'episode_index' not in single[0]
    for key in KEYS:
        assert batch[-1][key] == single[0][key], (key, batch[-1][key], single[0][key])
    # Different seeds are different episodes (the test can tell them apart).
    assert len({b['mean_error'] for b in batch}) == len(seeds)


def _children_of(pid: int) -> dict[int, str]:
    """{pid: command line} of the live child processes of ``pid`` (from /proc)."""
    out = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
            ppid = int(stat[stat.rindex(')') + 2:].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / 'cmdline').read_text().replace('\0', ' ')
        except (OSError, ValueError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        return (Path(f'/proc/{pid}/stat').read_text().split(')')[-1].split()[0]) != 'Z'
    except OSError:
        return False


def test_node_killed_mid_batch_fails_the_rest_and_leaves_no_process(tmp_path):
    seeds = [42, 43, 44]
    proc = subprocess.Popen([PY, str(SCRIPTS / 'run_stack.py'), '--method', 't2s', '--duration',
                             '2', '--seeds', '42-44', '--json', '--log-dir', str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    children: dict[int, str] = {}
    try:
        first = _read_line(proc, timeout_s=300)
        assert first['seed'] == 42 and first['reason'] == 'duration_reached'
        children = _children_of(proc.pid)
        assert {'controller_node.py', 'learner_node.py', 'sim_node.py'} <= {
            Path(cmd.split()[1]).name for cmd in children.values()}, children
        learner = next(p for p, cmd in children.items() if 'learner_node.py' in cmd)
        os.kill(learner, signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err[-3000:]
    rest = [json.loads(ln) for ln in out.splitlines() if ln.startswith('{')]
    assert [r['seed'] for r in rest] == seeds[1:]
    assert all(r['reason'] == 'batch_failed' and 'learner' in r['error'] for r in rest), rest
    assert 'episodes not completed: seeds [43, 44]' in err
    assert not [p for p in children if _alive(p)], 'orphan node processes'


# --------------------------------------------------------------------------- transitions
def _call(harness, client, request, timeout_s: float = 60.0):
    assert client.wait_for_service(timeout_sec=timeout_s), client.srv_name
    future = client.call_async(request)
    harness.wait_for(future.done, timeout_s, f'an answer from {client.srv_name}')
    return future.result()


def test_configure_with_a_bad_parameter_fails_and_the_node_stays_unconfigured(harness):
    harness.start('sim', 'sim_node.py', {'autostart': False})
    node = harness.node
    change = node.create_client(ChangeState, '/sim_node/change_state')
    get = node.create_client(GetState, '/sim_node/get_state')
    params = node.create_client(SetParameters, '/sim_node/set_parameters')

    def set_param(name, value) -> bool:
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return _call(harness, params, request).results[0].successful

    def transition(tid: int) -> bool:
        return _call(harness, change, ChangeState.Request(transition=Transition(id=tid))).success

    def state() -> str:
        return _call(harness, get, GetState.Request()).current_state.label

    assert state() == 'unconfigured'
    assert set_param('duration_s', -1.0)               # checked at configure, not here
    assert not transition(Transition.TRANSITION_CONFIGURE)
    assert state() == 'unconfigured'
    harness.wait_for_log('sim', "configure refused: parameter 'duration_s' = -1.0 must be > 0")
    assert not set_param('duration_s', 2)              # wrong type (integer for a double)
    assert set_param('duration_s', 2.0)
    assert transition(Transition.TRANSITION_CONFIGURE)
    assert state() == 'inactive'
    assert not set_param('seed', 43)                   # configured: parameters are fixed
    assert transition(Transition.TRANSITION_CLEANUP)
    assert state() == 'unconfigured' and set_param('seed', 43)
    assert harness.child('sim').proc.poll() is None     # the node is still there


def test_the_simulator_owns_the_episode_and_is_followed_to_its_end(harness):
    """Three processes, the simulator given a 24 s episode, the controller and learner at their
    defaults (only the method): every one of the 1200 steps is answered - no timeout, no
    failsafe, no weight timeout. Before the episode was announced, a controller left at its 20 s
    default stopped answering at step 1000."""
    watch = Watch.on(harness.node)
    harness.start('controller', 'controller_node.py', {'method': 't2s'})
    harness.start('learner', 'learner_node.py', {})
    harness.start('sim', 'sim_node.py', {'duration_s': 24.0, 'wait_subscribers': 2,
                                         'wait_applied_subscribers': 1})
    harness.wait_for(lambda: watch.done, 240.0, 'the end of the episode')
    harness.wait_for(lambda: watch.mpc_step() >= 1199, 10.0, 'the last diagnostics')
    assert watch.status['reason'] == 'duration_reached'
    assert watch.count('step') == 1200
    for key in ('timeouts', 'failsafe', 'late', 'rejected'):
        assert watch.count(key) == 0, (key, watch.status)
    last = watch.mpc[-1]
    assert int(last['solves']) >= 1200 and int(last['weight_timeouts']) == 0
    assert int(last['rejected_states']) == 0
    assert 'step 1000 is beyond' not in harness.log('controller')
