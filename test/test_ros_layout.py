# SPDX-License-Identifier: Apache-2.0
"""The ROS package layout: a colcon build gives what `ros2 run grass_sim grass_node` needs.

ros2cli is not installable from PyPI, so the test does what `ros2 run` does: find the package
prefix through the ament index, run `<prefix>/lib/grass_sim/grass_node`, and check that it
starts (with the installed default parameter file), reports ready and exits 0 on SIGINT.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).parent / 'colcon'
DOMAIN_ID = str(1 + (os.getpid() + 50) % 100)


@pytest.fixture(scope='module')
def install(tmp_path_factory) -> Path:
    """Build the package with colcon into a temporary workspace; return the install base."""
    if not COLCON.exists():
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    ws = tmp_path_factory.mktemp('ws')
    result = subprocess.run(
        [str(COLCON), '--log-base', str(ws / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install')],
        cwd=ws, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws / 'install'


def installed_env(install: Path) -> dict[str, str]:
    """Environment as after `source install/setup.bash`, for this package only."""
    prefix = install / 'grass_sim'
    site = prefix / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' / 'site-packages'
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(prefix)] + [p for p in [env.get('AMENT_PREFIX_PATH', '')] if p])
    env['PYTHONPATH'] = os.pathsep.join([str(site)] + [p for p in [env.get('PYTHONPATH')] if p])
    env['ROS_DOMAIN_ID'] = DOMAIN_ID
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    return env


def test_colcon_install_layout(install: Path) -> None:
    prefix = install / 'grass_sim'
    script = prefix / 'lib' / 'grass_sim' / 'grass_node'
    assert script.is_file() and os.access(script, os.X_OK)
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'grass_sim').is_file()
    assert (prefix / 'share' / 'grass_sim' / 'package.xml').is_file()
    assert (prefix / 'share' / 'grass_sim' / 'config' / 'grass_sim.yaml').is_file()
    assert (prefix / 'share' / 'grass_sim' / 'rviz' / 'grass_sim.rviz').is_file()


def test_ament_index_finds_the_package_and_its_parameter_file(install: Path) -> None:
    code = ('from ament_index_python.packages import get_package_prefix\n'
            'import grass_sim\n'
            'from grass_sim.ros import params\n'
            "print(get_package_prefix('grass_sim'))\n"
            'print(params.default_params_file())\n'
            'print(grass_sim.__file__)\n')
    result = subprocess.run([sys.executable, '-c', code], env=installed_env(install),
                            cwd=install, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    prefix, params_file, module = result.stdout.split()
    assert Path(prefix) == install / 'grass_sim'
    assert Path(params_file) == install / 'grass_sim/share/grass_sim/config/grass_sim.yaml'
    assert Path(module).is_relative_to(install)


def _executable(install: Path) -> Path:
    """What `ros2 run grass_sim grass_node` runs: <package prefix>/lib/grass_sim/grass_node."""
    code = ('from ament_index_python.packages import get_package_prefix\n'
            "print(get_package_prefix('grass_sim'))")
    prefix = subprocess.run([sys.executable, '-c', code], env=installed_env(install),
                            capture_output=True, text=True, timeout=60, check=True).stdout
    return Path(prefix.strip()) / 'lib' / 'grass_sim' / 'grass_node'


def test_installed_node_help(install: Path) -> None:
    result = subprocess.run([str(_executable(install)), '--help'], env=installed_env(install),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert 'field.size' in result.stdout and 'vehicles.tank.topic' in result.stdout
    assert str(install / 'grass_sim/share/grass_sim/config/grass_sim.yaml') in result.stdout


def test_installed_node_starts_and_exits_cleanly_on_sigint(install: Path, tmp_path) -> None:
    log = tmp_path / 'node.log'
    command = [str(_executable(install)), '--ros-args', '-p', 'field.size:=[8.0, 8.0]',
               '-p', 'field.blades_per_cell:=64', '-p', 'device:=cpu']
    with log.open('w') as out:
        proc = subprocess.Popen(command, env=installed_env(install), stdout=out,
                                stderr=subprocess.STDOUT, cwd=tmp_path)
        try:
            deadline = time.monotonic() + 120
            while 'ready:' not in log.read_text() and time.monotonic() < deadline:
                assert proc.poll() is None, log.read_text()
                time.sleep(0.2)
            text = log.read_text()
            assert 'ready:' in text, text
            time.sleep(1.0)                    # let it step and publish for a moment
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log.read_text()
    assert 'using the default parameter file' in text
    assert '4,096 blades (resident whole)' in text    # 8 x 8 cells of 64: -p beat the file
    assert 'Traceback' not in text and 'never retrieved' not in text
