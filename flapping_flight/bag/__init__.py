"""rosbag2-compatible MCAP bags, ROS-free (MCAP_ROSBAG2.md): write, read, decode, play plans.

``writer.BagWriter`` writes what recorder_node records; ``reader.BagReader`` (and the shortcuts
`read_arrays` / `read_topics`) reads our bags and real rosbag2 ones into Python objects or
numpy columns. Nothing here imports rclpy: the analysis runs in a plain venv.
"""

from .reader import (BagError, BagMessage, BagReader, BagWarning, read_arrays, read_topics,
                     TopicArrays, TopicInfo, TopicNotFoundError, UndecodableTopicError)
from .writer import BagWriter, WriterConfig

__all__ = [
    'BagError', 'BagMessage', 'BagReader', 'BagWarning', 'BagWriter', 'read_arrays',
    'read_topics', 'TopicArrays', 'TopicInfo', 'TopicNotFoundError', 'UndecodableTopicError',
    'WriterConfig',
]
