# SPDX-License-Identifier: Apache-2.0
"""ROS 2 adapter of grass_sim: the only package that imports rclpy or message packages.

`node` holds `GrassSimNode` and the `grass_node` entry point, `params` declares and converts
the node parameters, and `cdr` builds the CDR bytes of large messages with numpy.
"""
