"""protocol: the stmpc MAVLink 2 dialect, sans-IO.

Layer 0, the bottom: imports nothing of the project (numpy and pymavlink's generated module only).

This package contains no networking code, no threads and no clock of its own: bytes in,
messages out (as h11 does for HTTP). Transports (Zenoh, the in-memory link, the link emulator)
live elsewhere and call :meth:`Codec.encode`, :meth:`Codec.decode` and :meth:`Codec.feed`.

Errors: :class:`RemoteProtocolError` (and subclasses, each with a ``reason``) for what a peer
sent, :class:`LocalProtocolError` for misuse. See docs/protocol.md.
"""

from .codec import KEY_LEN, NEW_STREAM_MAX_AGE_S, Codec
from .errors import (
    BadCrc,
    BadSignature,
    IncompatFlags,
    InvalidContent,
    LocalProtocolError,
    MalformedFrame,
    Mavlink1Frame,
    ProtocolError,
    RemoteProtocolError,
    Replayed,
    TrajectoryTooLong,
    UnknownMessage,
    Unsigned,
)
from .keys import derive_key, generate_key, load_key
from .messages import (
    MAX_SAMPLES_PER_FRAME,
    InputTrajectory,
    InvalidMessage,
    Message,
    Mode,
    Reason,
    TrajectoryFlags,
    VehicleState,
    VehicleStatus,
    saturate,
)
from .packing import dequantize, quantize, quantize_values
from .validation import ContentLimits
from .wire import wire_size

__all__ = [
    # messages
    "Mode",
    "Reason",
    "TrajectoryFlags",
    "VehicleState",
    "InputTrajectory",
    "VehicleStatus",
    "Message",
    "MAX_SAMPLES_PER_FRAME",
    "saturate",
    # codec
    "Codec",
    "ContentLimits",
    "KEY_LEN",
    "NEW_STREAM_MAX_AGE_S",
    "wire_size",
    # packing
    "quantize",
    "quantize_values",
    "dequantize",
    # keys
    "generate_key",
    "derive_key",
    "load_key",
    # errors
    "ProtocolError",
    "RemoteProtocolError",
    "LocalProtocolError",
    "InvalidMessage",
    "TrajectoryTooLong",
    "MalformedFrame",
    "BadCrc",
    "UnknownMessage",
    "Unsigned",
    "BadSignature",
    "Replayed",
    "Mavlink1Frame",
    "IncompatFlags",
    "InvalidContent",
]
