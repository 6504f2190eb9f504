"""Shared helpers for the in-process ROS tests (one rclpy context per test module)."""

import os
import time
from typing import Callable

import rclpy


def ros_context(domain_id: int):
    """Yield an initialised rclpy context on `domain_id`, localhost-only discovery.

    Use as `yield from ros_context(DOMAIN_ID)` in a module-scoped fixture; the environment is
    restored and the context shut down afterwards.
    """
    saved = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    yield ctx
    ctx.try_shutdown()
    if saved is None:
        os.environ.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
    else:
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = saved


def spin_for(executor, seconds: float) -> None:
    """Spin `executor` for `seconds` of wall time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.005)


def spin_until(executor, done: Callable[[], bool], timeout: float) -> bool:
    """Spin `executor` until `done()` or `timeout` [s] passed; returns `done()`."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if done():
            return True
        executor.spin_once(timeout_sec=0.01)
    return done()
