# SPDX-License-Identifier: Apache-2.0
"""`grass-sim play` into the node with `use_sim_time` gives the offline replay's map (issue 4).

`bags/straight_tank.mcap` (the tank at 5 m/s along y = 0 for 5 s) is played at half speed by
`grass_sim.ros.play.BagPlayer` (raw bytes, the bag's QoS, `/clock` at 100 Hz) into a
GrassSimNode with `use_sim_time`, in this process; the same bag goes through
`grass_sim.apps.replay.replay_bag` with the same parameter file (a 12 m x 12 m field at 256 blades
per cell). Live, the steps follow the poses and the clock (dt varies by a few ms, a pose may
arrive a little late), offline dt is exactly 20 ms, so the maps agree within a tolerance, not
bit for bit: at least 90 % of the cells within 10 points, and the trampled cells (>= 10)
overlapping by at least 90 % (intersection over union).
"""

from __future__ import annotations

import os
from pathlib import Path
import threading
import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from ros_support import ros_context

from grass_sim.apps.replay import replay_bag
from grass_sim.io.params_file import read_param_file
from grass_sim.ros.node import GrassSimNode
from grass_sim.ros.play import BagPlayer

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / 'bags' / 'straight_tank.mcap'
DOMAIN_ID = 150 + (os.getpid() + 40) % 80     # never test_play's in the same process
SMALL = """\
grass_sim:
  ros__parameters:
    field.size: [12.0, 12.0]
    field.blades_per_cell: 256
"""
WITHIN = 10          # map points
CLOSE_SHARE = 0.90   # cells within WITHIN points
TRAMPLED = 10        # map value counted as trampled
OVERLAP = 0.90       # intersection over union of the trampled cells


@pytest.fixture(scope='module')
def context():
    yield from ros_context(DOMAIN_ID)


@pytest.fixture(scope='module')
def params_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('params') / 'small.yaml'
    path.write_text(SMALL)
    return path


def play_into_node(context, params_file: Path) -> tuple[np.ndarray, dict]:
    """Play the bag into a use_sim_time node; its final map and stats."""
    values = read_param_file(params_file)
    node = GrassSimNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {**values, 'use_sim_time': True,
                                           'device': 'cpu'}.items()])
    # Half speed: the node (50 Hz of sim time) then has 40 ms of wall time a step, so a loaded
    # 2-core machine keeps up (at full speed under load 4 it took 123 of the ~250 steps).
    player = BagPlayer(BAG, context=context, clock_hz=100.0, rate=0.5)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(player.node)
    try:
        publishers = list(player.publishers.values()) + [player.clock_publisher]
        deadline = time.monotonic() + 10.0
        while (not all(p.get_subscription_count() >= 1 for p in publishers)
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.01)
        assert all(p.get_subscription_count() >= 1 for p in publishers), 'no discovery'
        report: dict = {}
        thread = threading.Thread(target=lambda: report.update(r=player.run(delay_s=0.2)))
        thread.start()
        while thread.is_alive():
            executor.spin_once(timeout_sec=0.005)
        end = time.monotonic() + 1.0                        # the last poses and the clock
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.005)
        thread.join()
        assert report['r'].messages == 251 and not report['r'].interrupted
        with node._sim_lock:                                # noqa: SLF001 - a consistent map
            data = node.simulation.trampling_map().data.copy()
        return data, node.stats()
    finally:
        executor.shutdown()
        player.destroy()
        node.destroy_node()


def test_play_into_the_node_matches_the_offline_replay(context, params_file) -> None:
    offline = replay_bag(BAG, params=params_file, progress=False).map.data
    live, stats = play_into_node(context, params_file)
    # The trampled tiles of the 12 m field (8 m tiles from its corner): both columns, the
    # lower row (the tank drives along y = 0, within |y| < 2 m).
    assert live.shape == offline.shape == (32, 48)
    tank = stats['vehicles']['tank']
    assert tank['received'] >= 240 and tank['dropped'] == tank['rejected'] == 0
    assert stats['resets'] == 0 and stats['steps'] >= 200    # ~5 s of sim time at 50 Hz
    close = np.abs(live.astype(int) - offline.astype(int)) <= WITHIN
    assert close.mean() >= CLOSE_SHARE, close.mean()
    a, b = live >= TRAMPLED, offline >= TRAMPLED
    assert b.sum() > 100                                      # the track is there
    overlap = (a & b).sum() / (a | b).sum()
    assert overlap >= OVERLAP, overlap
