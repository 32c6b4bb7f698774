"""Session recording: stream a session to MCAP while it runs, read it back validated.

Topics, schemas and metadata records are described in this package's README.md.
"""

from hardware.recording.reader import (
    DEMONSTRATION_RESULT_EVENT,
    RecordingError,
    TopicInfo,
    demonstration_result,
    list_topics,
    read_session,
    validate_recording,
)
from hardware.recording.writer import McapSessionWriter, mcap_sink_factory

__all__ = [
    "DEMONSTRATION_RESULT_EVENT",
    "McapSessionWriter",
    "RecordingError",
    "TopicInfo",
    "demonstration_result",
    "list_topics",
    "mcap_sink_factory",
    "read_session",
    "validate_recording",
]
