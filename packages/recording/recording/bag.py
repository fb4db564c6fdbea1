"""rosbag2 MCAP bags: one import for the writer, the reader and recovery.

The parts live in ``bag_format`` (names, metadata.yaml), ``bag_writer`` (crash-tolerant split
writer), ``bag_reader`` (reads complete and footerless files) and ``recover`` (repair).
"""

from recording.bag_format import (  # noqa: F401
    METADATA,
    ROS_DISTRO,
    STORAGE,
    BagError,
    BagMessage,
    TopicSpec,
    qos_dict,
    write_metadata,
)
from recording.bag_reader import FileReport, mcap_files, read_messages, topic_specs  # noqa: F401
from recording.bag_writer import BagWriter  # noqa: F401
from recording.recover import RecoverReport, recover  # noqa: F401
