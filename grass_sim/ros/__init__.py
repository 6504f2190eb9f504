# SPDX-License-Identifier: Apache-2.0
"""ROS 2 adapter of grass_sim: the only package that imports rclpy or message packages.

`node` holds `GrassSimNode` (and re-exports `main.main`, the `grass_node` entry point),
`params` declares and converts the node parameters, `inputs` turns pose messages into poses,
`scheduler` decides when to step (no rclpy), `recording` writes the session, `workers` runs
the step and the outputs off the executor, `stats` builds the stats object, `markers` the
marker geometry (no rclpy), `play` plays bags live and `bench` holds the node's benchmark
scenarios.
"""
