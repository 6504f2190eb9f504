# SPDX-License-Identifier: Apache-2.0
"""Benchmark scenario of the ROS 2 node under load: `node_load`.

Registered with `grass_sim.bench.registry` on import (listed in its SCENARIO_MODULES). The node
runs in this process, in a private rclpy context on its own ROS domain with localhost-only
discovery (`grass_sim.ros.bench.private_context`); FLEET, a publisher process, sends the poses
of LOAD_VEHICLES vehicles at LOAD_RATE_HZ each, each on its own circle around the field's
centre at 5 m/s.

Quick mode: a 12 m x 12 m field at 256 blades per cell, shorter runs.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

import numpy as np

from grass_sim.bench.registry import scenario, summarize
from grass_sim.ros.bench import node_overrides, private_context, probe_process, restore_switch

LOAD_VEHICLES = 10
"""Vehicles of `node_load`."""
LOAD_RATE_HZ = 100.0
"""Pose rate of each of them [Hz]."""

FLEET = """
import math, signal, sys, time, rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.signals import SignalHandlerOptions
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('fleet')
count, rate, radius, speed = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), 5.0
pubs = [node.create_publisher(PoseStamped, f'/v{k}/pose', 10) for k in range(count)]
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
while not stop and any(p.get_subscription_count() == 0 for p in pubs):
    rclpy.spin_once(node, timeout_sec=0.01)
t0, sent, msg = time.monotonic(), 0, PoseStamped()
msg.header.frame_id = 'map'
while not stop:
    now = time.monotonic()
    for k, pub in enumerate(pubs):     # each vehicle on its own circle around the centre
        angle = speed * (now - t0) / radius + 2.0 * math.pi * k / count
        msg.header.stamp = node.get_clock().now().to_msg()
        msg.pose.position.x = radius * math.cos(angle)
        msg.pose.position.y = radius * math.sin(angle)
        yaw = angle + 0.5 * math.pi
        msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        pub.publish(msg)
        sent += 1
    time.sleep(max(0.0, t0 + sent / count / rate - time.monotonic()))
print(sent, flush=True)
"""
"""A publisher process (as a fleet simulator would be): `count` vehicles at `rate` Hz each."""


def fleet_process(context: Any, count: int, rate_hz: float, radius: float):
    """FLEET with `count` vehicles at `rate_hz` on circles of `radius` [m]; the dict gets
    `poses_sent` at exit."""
    return probe_process(context, FLEET, [str(count), str(rate_hz), str(radius)],
                         lambda out: {'poses_sent': int(out.split()[-1])})


@scenario('node_load', needs=('rclpy',))
def bench_node_load(device: str, quick: bool) -> list[dict]:
    """The default node under load: LOAD_VEHICLES tanks at LOAD_RATE_HZ each (another
    process), markers at the default rate. Reports the achieved step rate against the 50 Hz
    asked for, the node's `behind` flag and pose-to-map latency, and what the inputs counted;
    `ms_per_step_*` are the node's step times."""
    from rclpy.executors import SingleThreadedExecutor

    from grass_sim.ros.main import _shutdown_executor, SWITCH_INTERVAL_S
    from grass_sim.ros.node import GrassSimNode

    duration = 4.0 if quick else 20.0
    names = [f'v{k}' for k in range(LOAD_VEHICLES)]
    extra: dict[str, Any] = {'vehicles': names}
    for name in names:
        extra[f'vehicles.{name}.topic'] = f'/{name}/pose'
        extra[f'vehicles.{name}.scale'] = [0.5, 0.5, 0.5]
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    samples: list[dict] = []
    with private_context() as context, restore_switch(switch):
        node = GrassSimNode(context=context,
                            parameter_overrides=node_overrides(device, quick, **extra))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        try:
            with fleet_process(context, LOAD_VEHICLES, LOAD_RATE_HZ,
                               3.0 if quick else 10.0) as sent:
                start = time.monotonic()
                while time.monotonic() - start < duration:
                    time.sleep(0.5)
                    samples.append(node.stats())
        finally:
            stats = node.stats()
            _shutdown_executor(executor)
            spinner.join(timeout=5.0)
            node.destroy_node()
    late = [s for s in samples if s['vehicles']['v0']['received'] > 0][2:] or samples[-1:]
    rates = [s['step_rate_hz'] for s in late]
    counts = {key: sum(v[key] for v in stats['vehicles'].values())
              for key in ('received', 'applied', 'superseded', 'rejected', 'dropped')}
    sim = node.simulation
    step_times = list(node._counts.step_times)    # noqa: SLF001 - the node's step times [ms]
    return [summarize(
        'node_load_10_vehicles_100hz', sim.field.blade_count, sim.device,
        step_times or [float('nan')], vehicles=LOAD_VEHICLES,
        pose_rate_hz=LOAD_RATE_HZ, sim_rate_hz=stats.get('sim_rate_hz', 50.0),
        step_rate_hz_median=round(float(np.median(rates)), 2) if rates else None,
        step_rate_hz_min=round(float(np.min(rates)), 2) if rates else None,
        behind_share=round(sum(s['behind'] for s in late) / max(1, len(late)), 2),
        pose_to_map_ms_p99=round(stats['pose_to_map_ms_p99'], 3),
        node_steps=stats['steps'], duration_s=duration, poses_sent=sent.get('poses_sent'),
        **{f'poses_{k}': v for k, v in counts.items()})]
