"""rosbag2-compatible MCAP recording, reading and playback (no ros2 CLI needed).

Modules: :mod:`~dfls_ros.bag.writer` (:class:`BagWriter`), :mod:`~dfls_ros.bag.reader`
(:class:`BagReader`, recovery of truncated/corrupt files), :mod:`~dfls_ros.bag.metadata`
(``metadata.yaml`` v9), :mod:`~dfls_ros.bag.mcap_io` (fast MCAP file writer),
:mod:`~dfls_ros.bag.schema` (``ros2msg`` definitions),
:mod:`~dfls_ros.bag.qos`, :mod:`~dfls_ros.bag.recorder` (``mcap_recorder`` node) and
:mod:`~dfls_ros.bag.player` (``bag_player``).  Importing this package does not import rclpy.
"""

from dfls_ros.bag.metadata import BagMetadata
from dfls_ros.bag.reader import BagMessage, BagReader, RecoveryReport
from dfls_ros.bag.writer import BagError, BagWriter

__all__ = ['BagError', 'BagMessage', 'BagMetadata', 'BagReader', 'BagWriter', 'RecoveryReport']
