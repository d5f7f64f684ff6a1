"""rosbag2-compatible MCAP bags: a crash-safe writer and a reader that tolerates a cut-off file.

The writer produces what rosbag2's MCAP storage plugin (Jazzy) writes: profile ``ros2``, one
``ros2msg`` schema per type, ``cdr`` channels with ``offered_qos_profiles`` and
``topic_type_hash`` metadata, a ``rosbag2`` metadata record, statistics, chunk and message
indexes, and ``metadata.yaml`` (version 9) beside the file. Two things go beyond rosbag2 so that
a recorder killed with SIGKILL keeps what it wrote:

- chunks are closed by time: once the oldest message of the open chunk is ``flush_period_s``
  old, the chunk is compressed and written to the OS (checked on every write and on
  ``flush_if_due``), so a kill loses at most about one flush period;
- after every write the file ends with a provisional ``DataEnd`` + ``Footer`` (no summary) +
  magic, which the next write overwrites. At any moment between writes the file is therefore a
  complete MCAP without a summary, which the mcap reader, rosbags and rosbag2 (by a fallback
  scan) read as they find it. Only a kill inside the one ``pwritev`` call of a chunk can leave a
  cut-off record; ``BagReader`` then reads up to the last complete chunk and says so.

No rclpy here: the reader and writer work on CDR bytes; ``deepforge_ros.commands.replay`` and
the recorder node do the ROS side.

The package, one module per concern: ``writer`` (BagWriter), ``reader`` (BagReader),
``mcap_file`` (one file read with bounded memory), ``summary`` (what a bag holds), ``qos``,
``yaml_writer``, ``type_hash``, ``paths`` (run ids), ``format`` (constants, limits, record
primitives) and ``errors``. Everything public is importable from ``deepforge_ros.io.bag``.
"""

from deepforge_ros.io.bag.decoding import MessageDecoder, bag_decoder
from deepforge_ros.io.bag.errors import BagError, BagWriteError
from deepforge_ros.io.bag.format import (
    COMPRESSIONS,
    CUSTOM_INCOMPLETE_KEY,
    CUSTOM_NAMESPACE_KEY,
    CUSTOM_RUN_ID_KEY,
    DEFAULT_BAG_ROOT,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_FLUSH_PERIOD_S,
    DEFAULT_RESERVE_BYTES,
    INFINITE_DURATION,
    LIBRARY,
    MAGIC,
    MAX_CHUNK_BYTES,
    MAX_MESSAGE_BYTES,
    MAX_METADATA_YAML_BYTES,
    MAX_RECORD_BYTES,
    MAX_SUMMARY_BYTES,
    MESSAGE_ENCODING,
    METADATA_FILE,
    METADATA_RECORD,
    METADATA_VERSION,
    PROFILE,
    RESERVE_FILE,
    ROS_DISTRO,
    SCHEMA_ENCODING,
    STORAGE_IDENTIFIER,
)
from deepforge_ros.io.bag.paths import bag_file_name, default_bag_directory, new_run_id
from deepforge_ros.io.bag.qos import (
    offered_qos_profile,
    parse_offered_qos_profiles,
    qos_spec_from_profiles,
)
from deepforge_ros.io.bag.reader import BagReader, read_summary
from deepforge_ros.io.bag.summary import BagMessage, BagSummary, TopicSummary, VerifyReport
from deepforge_ros.io.bag.type_hash import type_hash, type_hash_or_empty
from deepforge_ros.io.bag.writer import BagWriter
from deepforge_ros.io.bag.yaml_writer import dump_yaml

__all__ = [
    "COMPRESSIONS", "CUSTOM_INCOMPLETE_KEY", "CUSTOM_NAMESPACE_KEY", "CUSTOM_RUN_ID_KEY",
    "DEFAULT_BAG_ROOT", "DEFAULT_CHUNK_SIZE", "DEFAULT_FLUSH_PERIOD_S", "DEFAULT_RESERVE_BYTES",
    "INFINITE_DURATION", "LIBRARY", "MAGIC", "MAX_CHUNK_BYTES", "MAX_MESSAGE_BYTES",
    "MAX_METADATA_YAML_BYTES", "MAX_RECORD_BYTES", "MAX_SUMMARY_BYTES", "MESSAGE_ENCODING",
    "METADATA_FILE", "METADATA_RECORD", "METADATA_VERSION", "PROFILE", "RESERVE_FILE",
    "ROS_DISTRO", "SCHEMA_ENCODING", "STORAGE_IDENTIFIER", "BagError", "BagMessage", "BagReader",
    "BagSummary", "BagWriteError", "BagWriter", "MessageDecoder", "TopicSummary",
    "VerifyReport", "bag_decoder", "bag_file_name",
    "default_bag_directory", "dump_yaml", "new_run_id", "offered_qos_profile",
    "parse_offered_qos_profiles", "qos_spec_from_profiles", "read_summary", "type_hash",
    "type_hash_or_empty",
]
