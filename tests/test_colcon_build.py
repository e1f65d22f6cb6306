"""``colcon build`` of ros2_ws/ puts runnable node executables where ``ros2 run`` looks.

The workspace is built once per test session into a temporary build/install base (the source tree
is not touched). The installed executables are then run with the install's site-packages on
PYTHONPATH and its prefixes on AMENT_PREFIX_PATH (colcon's ``local_setup.sh`` needs a ROS
installation to source; this is what it would set for these packages).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip('colcon_core', reason='colcon (colcon-common-extensions) is not installed')

pytestmark = pytest.mark.nodes

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from t2s_common.core import topics  # noqa: E402
from t2s_common.ros.conversions import diagnostics_to_dict  # noqa: E402
from t2s_common.ros.qos import LATCHED  # noqa: E402
from t2s_tools.stack.processes import private_domain, ros_env  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / 'ros2_ws' / 'src'
PACKAGES = ('t2s_common', 't2s_controller', 't2s_learner', 't2s_sim', 't2s_tools')
EXECUTABLES = {'t2s_sim': 'sim_node', 't2s_controller': 'controller_node',
               't2s_learner': 'learner_node', 't2s_tools': 'recorder_node'}
PY = f'python{sys.version_info.major}.{sys.version_info.minor}'


def colcon_command() -> list[str]:
    script = Path(sys.executable).with_name('colcon')
    if script.is_file():
        return [str(script)]
    found = shutil.which('colcon')
    if found:
        return [found]
    return [sys.executable, '-c', 'import sys; from colcon_core.command import main; sys.exit(main())']


@pytest.fixture(scope='module')
def install(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp('colcon')
    env = dict(os.environ)
    env['PATH'] = f'{Path(sys.executable).parent}{os.pathsep}{env.get("PATH", "")}'
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    cmd = [*colcon_command(), '--log-base', str(base / 'log'), 'build',
           '--base-paths', str(SRC), '--build-base', str(base / 'build'),
           '--install-base', str(base / 'install')]
    proc = subprocess.run(cmd, cwd=base, env=env, capture_output=True, text=True, timeout=300,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}'
    assert f'{len(PACKAGES)} packages finished' in proc.stdout, proc.stdout[-2000:]
    return base / 'install'


def install_env(install: Path, base_env: dict[str, str] | None = None) -> dict[str, str]:
    """Environment that uses the colcon install instead of the venv's editable packages."""
    env = dict(base_env if base_env is not None else os.environ)
    site = [str(install / pkg / 'lib' / PY / 'site-packages') for pkg in PACKAGES]
    env['PYTHONPATH'] = os.pathsep.join(site)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([*(str(install / pkg) for pkg in PACKAGES),
                                                sys.prefix])
    return env


def stop(proc: subprocess.Popen) -> None:
    """SIGINT a node process (a clean shutdown), SIGKILL it if it does not exit within 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------------------------ layout
@pytest.mark.parametrize('package, exe', sorted(EXECUTABLES.items()))
def test_node_executables_are_installed_where_ros2_run_looks(install, package, exe):
    path = install / package / 'lib' / package / exe
    assert path.is_file(), sorted(p.name for p in (install / package / 'lib').iterdir())
    assert os.access(path, os.X_OK)
    first = path.read_text().splitlines()[0]
    assert first.startswith('#!') and 'python' in first


@pytest.mark.parametrize('package', PACKAGES)
def test_package_xml_config_and_index_are_installed(install, package):
    share = install / package / 'share' / package
    assert (share / 'package.xml').read_bytes() == (SRC / package / 'package.xml').read_bytes()
    source_yaml = sorted(p.name for p in (SRC / package / 'config').glob('*.yaml'))
    installed_yaml = sorted(p.name for p in (share / 'config').glob('*.yaml')) \
        if (share / 'config').is_dir() else []
    assert installed_yaml == source_yaml
    for name in source_yaml:
        assert (share / 'config' / name).read_bytes() == \
            (SRC / package / 'config' / name).read_bytes()
    assert (install / package / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / package).is_file()
    assert (install / package / 'lib' / PY / 'site-packages' / package / '__init__.py').is_file()


def test_every_node_has_its_yaml_installed(install):
    for package, exe in EXECUTABLES.items():
        if package == 't2s_tools':
            continue  # the recorder has no parameter file yet
        assert (install / package / 'share' / package / 'config' / f'{exe}.yaml').is_file()


def test_installed_packages_find_their_config_through_the_ament_index(install):
    probe = (
        'import json, t2s_common, t2s_sim, t2s_controller\n'
        'from t2s_common.core.methods import config_dir as methods_dir, load_method\n'
        'from t2s_common.core.config import config_dir\n'
        'print(json.dumps({"t2s_common": t2s_common.__file__, "t2s_sim": t2s_sim.__file__,\n'
        '  "methods_dir": str(methods_dir()),\n'
        '  "sim_config": str(config_dir("t2s_sim", t2s_sim.__file__)),\n'
        '  "t2s_params": load_method("t2s").network.n_params}))\n')
    proc = subprocess.run([sys.executable, '-c', probe], env=install_env(install),
                          capture_output=True, text=True, timeout=120, cwd=install)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ('t2s_common', 't2s_sim', 'methods_dir', 'sim_config'):
        assert Path(found[key]).is_relative_to(install), (key, found[key])
    assert found['methods_dir'] == str(install / 't2s_common' / 'share' / 't2s_common' / 'config')
    assert found['sim_config'] == str(install / 't2s_sim' / 'share' / 't2s_sim' / 'config')
    assert found['t2s_params'] == 6979


# ------------------------------------------------------------------------------ it runs
def test_installed_sim_node_starts_and_publishes(install, tmp_path):
    exe = install / 't2s_sim' / 'lib' / 't2s_sim' / 'sim_node'
    log_path = tmp_path / 'sim_node.log'
    statuses: list[dict[str, str]] = []
    with private_domain() as domain, pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_DOMAIN_ID', str(domain))
        mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        rclpy.init(domain_id=domain)
        node = rclpy.create_node('colcon_probe')
        node.create_subscription(DiagnosticArray, topics.SIM_STATUS,
                                 lambda m: statuses.append(diagnostics_to_dict(m)), LATCHED)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # No controller: every step times out after 0.2 s and gets the failsafe command; 5 steps.
        args = ['--ros-args', '-p', 'duration_s:=0.1', '-p', 'wait_subscribers:=0',
                '-p', 'command_timeout_s:=0.2', '-p', 'max_timeouts:=10']
        with open(log_path, 'w') as log:
            proc = subprocess.Popen([str(exe), *args], stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=install_env(install, ros_env(domain)),
                                    start_new_session=True)
        try:
            deadline = time.monotonic() + 90.0
            while not ('episode ended' in log_path.read_text()
                       and any(s.get('done') == 'true' for s in statuses)):
                executor.spin_once(timeout_sec=0.05)
                assert proc.poll() is None, f'sim_node exited {proc.returncode}:\n{log_path.read_text()}'
                assert time.monotonic() < deadline, f'no end of episode:\n{log_path.read_text()}'
        finally:
            stop(proc)
            node.destroy_node()
            rclpy.try_shutdown()
    log_text = log_path.read_text()
    assert 'episode ended after 5 steps: duration_reached' in log_text
    done = next(s for s in statuses if s.get('done') == 'true')
    assert done['reason'] == 'duration_reached'
    assert done['step'] == '5' and done['timeouts'] == '5' and done['failsafe'] == '5'
    assert proc.returncode == 0, log_text   # SIGINT is a clean shutdown


def test_installed_sim_and_controller_fly_an_episode_together(install, tmp_path):
    """The colcon-installed executables talk to each other: 1 s of lockstep, no timeouts."""
    sim_exe = install / 't2s_sim' / 'lib' / 't2s_sim' / 'sim_node'
    ctrl_exe = install / 't2s_controller' / 'lib' / 't2s_controller' / 'controller_node'
    logs = {name: tmp_path / f'{name}.log' for name in ('sim', 'controller')}
    procs = {}
    with private_domain() as domain:
        env = install_env(install, ros_env(domain))
        try:
            for name, exe, args in (
                    ('controller', ctrl_exe, ['-p', 'duration_s:=1.0']),
                    ('sim', sim_exe, ['-p', 'duration_s:=1.0', '-p', 'wait_subscribers:=1'])):
                with open(logs[name], 'w') as log:
                    procs[name] = subprocess.Popen(
                        [str(exe), '--ros-args', *args], stdout=log, stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL, env=env, start_new_session=True)
            deadline = time.monotonic() + 120.0
            while 'episode ended' not in logs['sim'].read_text():
                for name, proc in procs.items():
                    assert proc.poll() is None, f'{name} exited:\n{logs[name].read_text()}'
                assert time.monotonic() < deadline, logs['sim'].read_text()
                time.sleep(0.1)  # polling a log file for a condition, with a deadline
        finally:
            for proc in procs.values():
                stop(proc)
    sim_log = logs['sim'].read_text()
    assert 'episode ended after 50 steps: duration_reached' in sim_log, sim_log
    assert "'timeouts': 0" in sim_log and "'failsafe': 0" in sim_log, sim_log
    assert 'MPC of the planar plant built' in logs['controller'].read_text()


def test_the_composed_container_is_installed(install):
    """`ros2 run t2s_tools composed --nodes controller,learner,sim` (t2s_tools/nodes/composed.py)."""
    exe = install / 't2s_tools' / 'lib' / 't2s_tools' / 'composed'
    assert exe.is_file() and os.access(exe, os.X_OK)
    proc = subprocess.run([str(exe), '--nodes', 'planner'], env=install_env(install),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and 'unknown node' in proc.stderr  # it is t2s_tools.nodes.composed
