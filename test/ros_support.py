"""Shared helpers for the in-process ROS tests (one rclpy context per test module)."""

import os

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
