"""Sessions on disk without a ROS graph: MCAP writing and reading the way rosbag2 Jazzy does.

Nothing in this package imports rclpy or a `*_msgs` Python package: message definitions and
type hashes come from the `share/<pkg>/msg/` files that the ROS wheels install, and CDR is
decoded from the schema text stored in each bag. All times are integer nanoseconds.
"""

from grass_sim.io.bag_reader import (
    BagContents,
    BagMessage,
    iter_messages,
    open_bag,
    pose_tracks,
    PoseTrack,
    read_pose_tracks,
    TopicInfo,
)
from grass_sim.io.mcap_writer import SessionWriter, write_metadata_yaml
from grass_sim.io.qos import (
    make_profile,
    MAP_LATCHED,
    offered_qos_yaml,
    parse_offered_qos,
    RELIABLE_VOLATILE,
    SENSOR_DATA,
)
from grass_sim.io.ros_types import message_definition, normalize_type_name, type_hash

__all__ = [
    'BagContents', 'BagMessage', 'iter_messages', 'MAP_LATCHED', 'make_profile',
    'message_definition', 'normalize_type_name', 'offered_qos_yaml', 'open_bag',
    'parse_offered_qos', 'pose_tracks', 'PoseTrack', 'read_pose_tracks', 'RELIABLE_VOLATILE',
    'SENSOR_DATA', 'SessionWriter', 'TopicInfo', 'type_hash', 'write_metadata_yaml',
]
