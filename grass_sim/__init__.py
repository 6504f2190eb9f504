"""grass_sim: grass trampled by vehicles, simulated with Warp (after Qiu et al., "Simulation of
Treading on Grassland"), with a ROS 2 node, trampling maps and MCAP sessions.

The core (this package minus `grass_sim.ros`) imports no rclpy.
"""

__version__ = '0.1.0'
