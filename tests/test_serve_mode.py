"""Serve mode: one set of node processes runs many episodes (docs/performance.md, "Serve mode").

* ``run_node --serve`` with a trivial node: episodes from stdin, parameter overrides, acks on stdout,
  clean exit on EOF; the flag is stripped before rclpy sees the arguments.
* ``run_stack.py --seeds``: a batch gives bit-identical ē and update counts to the same seeds run one
  by one (t2s and nominal); each episode's MCAP is complete and holds only its own episode.
* A node killed mid-batch: run_stack reports the lost episodes, exits non-zero and leaves no process.

Every process spawned here runs on a private ROS domain and is stopped in ``finally``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest

from t2s_common.ros.node_main import split_serve_flag
from t2s_tools.stack.processes import SCRIPTS, private_domain, ros_env

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable

TRIVIAL_NODE = textwrap.dedent('''
    import os
    import sys
    from rclpy.node import Node
    from t2s_common.ros.node_main import run_node

    class Trivial(Node):
        """Declares two parameters; ``finish_now`` makes it end its episode on its own."""

        def __init__(self, parameter_overrides=None):
            super().__init__('trivial', parameter_overrides=parameter_overrides)
            self.seed = self.declare_parameter('seed', 0).value
            self.tag = self.declare_parameter('tag', 'none').value
            self.finished = self.declare_parameter('finish_now', False).value
            print(f'built seed={self.seed} tag={self.tag}', file=sys.stderr, flush=True)

        def close(self):
            print(f'closed seed={self.seed}', file=sys.stderr, flush=True)
            # What a C/C++ library does: write to file descriptor 1, no newline, right before the
            # acknowledgement. It must go to the log, not into the reply line.
            os.write(1, b'library noise, no newline ')
            print('python print to stdout', flush=True)

    raise SystemExit(run_node(Trivial, sys.argv))
''')


def test_split_serve_flag_only_before_ros_args():
    assert split_serve_flag(['x.py', '--serve', '--ros-args', '-p', 'a:=1']) == (
        ['x.py', '--ros-args', '-p', 'a:=1'], True)
    assert split_serve_flag(['x.py', '--ros-args', '-p', 'a:=1']) == (
        ['x.py', '--ros-args', '-p', 'a:=1'], False)
    assert split_serve_flag(['x.py', '--ros-args', '--serve'])[1] is False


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


def test_run_node_serves_episodes_from_stdin(tmp_path):
    script = tmp_path / 'trivial_node.py'
    script.write_text(TRIVIAL_NODE)
    with private_domain() as domain:
        proc = subprocess.Popen([PY, str(script), '--serve', '--ros-args', '-p', 'tag:=cli'],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=ros_env(domain))
        try:
            for seed in (43, 44):
                proc.stdin.write(json.dumps({'params': {'seed': seed}}) + '\n')
                proc.stdin.write(json.dumps({'end': True}) + '\n')
                proc.stdin.flush()
                assert _read_line(proc) == {'ended': True, 'status': 0}
            # A node that sets ``finished`` itself still waits for the end request.
            proc.stdin.write(json.dumps({'params': {'seed': 45, 'tag': 'over',
                                                    'finish_now': True}}) + '\n')
            proc.stdin.flush()
            time.sleep(0.5)
            assert proc.poll() is None
            proc.stdin.write(json.dumps({'end': True}) + '\n')
            proc.stdin.flush()
            assert _read_line(proc) == {'ended': True, 'status': 0}
            proc.stdin.close()  # EOF: clean exit
            assert proc.wait(timeout=30) == 0
            err = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert 'built seed=43 tag=cli' in err and 'closed seed=43' in err
    assert 'built seed=44 tag=cli' in err and 'closed seed=44' in err
    assert 'built seed=45 tag=over' in err
    assert err.index('closed seed=43') < err.index('built seed=44')
    assert proc.stdout.read() == ''  # nothing but the acks on stdout
    assert err.count('library noise, no newline python print to stdout') == 3  # in the log


def test_run_node_serve_exits_cleanly_on_sigterm(tmp_path):
    script = tmp_path / 'trivial_node.py'
    script.write_text(TRIVIAL_NODE)
    with private_domain() as domain:
        proc = subprocess.Popen([PY, str(script), '--serve'], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=ros_env(domain))
        try:
            proc.stdin.write(json.dumps({'params': {'seed': 1}}) + '\n')
            proc.stdin.flush()
            deadline = time.monotonic() + 60
            while 'built seed=1' not in (line := proc.stderr.readline()):
                assert line and time.monotonic() < deadline
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
            assert 'closed seed=1' in proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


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


@pytest.mark.parametrize('method,duration_s', [('t2s', 3.0), ('nominal', 2.0)])
def test_batch_is_bit_identical_to_single_runs(tmp_path, method, duration_s):
    """The key property: episodes on reused processes are exactly the episodes run alone."""
    from t2s_tools.bag.reader import episode_from_log, topic_infos

    seeds = (42, 43, 44)
    common = ['--method', method, '--task', 'stabilization', '--disturbance', 'periodic',
              '--duration', str(duration_s)]

    def batch_args(bdir: Path) -> list[str]:
        return [*common, '--seeds', ','.join(map(str, seeds)),
                '--record', str(bdir / 'batch-{seed}.mcap'), '--log-dir', str(bdir / 'logs')]

    bdir = tmp_path / 'batch'
    status, batch, err = _run_stack(batch_args(bdir))
    if 'no acknowledgement within' in err or 'cannot serve another episode' in err:
        # Known, rare (about 1 CI run in 5): rclpy/Fast DDS hangs in destroy_node() after the
        # episode; run_stack replaces that node's process and the batch goes on (tested below).
        # Keep run_stack's report (with the node's Python stacks) visible in the CI output.
        warnings.warn(f'a served node was replaced after its teardown hung; run_stack said:\n'
                      f'{err[-6000:]}')
    assert status == 0, err[-3000:]
    assert [b['seed'] for b in batch] == list(seeds)
    assert [b['episode_index'] for b in batch] == [0, 1, 2]
    n = int(round(duration_s * 50))
    for seed, b in zip(seeds, batch):
        rc, single, err = _run_stack([*common, '--seed', str(seed),
                                      '--record', str(tmp_path / f'single-{seed}.mcap'),
                                      '--log-dir', str(tmp_path / f'single-{seed}')])
        assert rc == 0, err[-3000:]
        assert len(single) == 1 and 'episode_index' not in single[0]
        for key in KEYS:
            assert b[key] == single[0][key], (seed, key, b[key], single[0][key])
        assert b['steps'] == n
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
        assert len(children) == 4, children  # recorder, controller, learner, sim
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


@pytest.mark.parametrize('where', ['thread', 'main'])
def test_a_node_whose_destruction_hangs_is_replaced_and_the_batch_goes_on(tmp_path, where):
    """rclpy/Fast DDS can hang in destroy_node (seen in CI): the node acknowledges with
    ``restart``, exits, and run_stack starts a fresh process for the next episode; the batch's
    numbers are those of a batch without the hang. Injected with T2S_TEST_HANG_DESTROY_AT_EPISODE
    (every served node of the stack hangs after its second episode). ``main``: the hang blocks the
    whole process (no acknowledgement); run_stack replaces it after ``--ack-timeout``."""
    seeds = '42,43,44'
    common = ['--method', 'nominal', '--task', 'stabilization', '--disturbance', 'periodic',
              '--duration', '2.0', '--seeds', seeds, '--no-record']
    status, clean, err = _run_stack([*common, '--log-dir', str(tmp_path / 'clean')])
    assert status == 0, err[-3000:]
    # thread: the node gives up on the destruction after DESTROY_TIMEOUT_S (10 s) and asks to be
    # replaced, within the acknowledgement timeout; main: it never answers.
    inject, ack_timeout = ('1', '25') if where == 'thread' else ('1:main', '8')
    status, hung, err = _run_stack([*common, '--log-dir', str(tmp_path / 'hung'), '--ack-timeout',
                                    ack_timeout], env={'T2S_TEST_HANG_DESTROY_AT_EPISODE': inject})
    assert status == 0, err[-3000:]
    assert [h['mean_error'] for h in hung] == [c['mean_error'] for c in clean]
    assert all(h['steps'] == 100 and h['reason'] == 'duration_reached' for h in hung)
    for name in ('sim', 'controller'):
        old_log = (tmp_path / 'hung' / f'{name}.log.1').read_text()
        if where == 'thread':
            assert f'{name} cannot serve another episode' in err
            assert 'destroying the node did not end' in old_log
        else:
            assert f'{name}: no acknowledgement within 8.0 s' in err
            assert 'killing it and starting a fresh process' in err
            assert 'destroy' in old_log  # its stacks, written on SIGUSR1, show where it hung
        assert 'destroying the node did not end' not in (tmp_path / 'hung' / f'{name}.log').read_text()
