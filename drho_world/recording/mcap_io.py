"""The run-file reader, ``protocol.runfile``, under the name drho_world's tools import it by."""

from protocol.runfile import (
    DRHO_METADATA,
    MCAP_MAGIC,
    RECORD_SIZE_LIMIT,
    STATS_METADATA,
    NotMcapError,
    RawMessage,
    RecordingError,
    RunFile,
    check_mcap,
    relative_key,
)

__all__ = [
    "DRHO_METADATA",
    "MCAP_MAGIC",
    "RECORD_SIZE_LIMIT",
    "STATS_METADATA",
    "NotMcapError",
    "RawMessage",
    "RecordingError",
    "RunFile",
    "check_mcap",
    "relative_key",
]
