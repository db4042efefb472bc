"""The three stmpc messages as frozen dataclasses, validated where they are built.

Field names are the dialect's (``protocol/stmpc.xml``). Times are milliseconds on the vehicle's
clock since the run's epoch (uint32, no wrap-around: a run is shorter than 49 days); positions
are metres and headings radians, world frame.

Rule: a message holds exactly what the wire carries. Floats are rounded to float32 when the
message is built, so ``decode(encode(m)) == m`` for every message that can be built. A value the
wire cannot carry raises :class:`InvalidMessage` (a :class:`LocalProtocolError`) naming the field;
the codec turns the same check on received frames into :class:`InvalidContent`.
"""

from __future__ import annotations

import math
import numbers
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, TypeAlias

from .errors import LocalProtocolError, TrajectoryTooLong

__all__ = [
    "Mode",
    "Reason",
    "TrajectoryFlags",
    "VehicleState",
    "InputTrajectory",
    "VehicleStatus",
    "Message",
    "InvalidMessage",
    "MAX_SAMPLES_PER_FRAME",
    "CODE_MAX",
]

# One frame's payload is at most 255 bytes; the trajectory's fixed fields take 16 of them
# (2 x uint32, 3 x uint16, 2 x uint8), which leaves 239 bytes, i.e. 79 samples of 3 int8 codes.
# The dialect's codes array is int8[237] = 3 * 79 (tests check both numbers against the XML).
MAX_SAMPLES_PER_FRAME = 79
CODE_MAX = 127  # codes are in [-127, 127]; -128 is not used, so the scale is symmetric

_UINT16 = 0xFFFF
_UINT32 = 0xFFFF_FFFF
_FLOAT32 = struct.Struct("<f")


class Mode(IntEnum):
    """What the vehicle is doing with its thrusters (dialect enum STMPC_MODE)."""

    WAITING = 0
    MPC = 1
    LOCAL = 2
    FAILSAFE = 3


class Reason(IntEnum):
    """Why the vehicle sent a state or status (dialect enum STMPC_REASON)."""

    START = 0
    TRIGGER = 1
    EVENT = 2
    LOCAL_ENTERED = 3
    RETRY = 4
    FAILSAFE_ENTERED = 5
    TERMINAL_LEFT = 6
    END = 7


class TrajectoryFlags(IntFlag):
    """Options of one trajectory (dialect enum STMPC_TRAJECTORY_FLAGS)."""

    NONE = 0
    DUAL_MODE = 1
    EVENT_CHECK = 2


_ALL_FLAGS = int(TrajectoryFlags.DUAL_MODE | TrajectoryFlags.EVENT_CHECK)


class InvalidMessage(LocalProtocolError):
    """A message was built with a value the protocol cannot carry; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.detail = message


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _uint(obj: Any, name: str, maximum: int, minimum: int = 0) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidMessage(name, f"expected an integer, got {value!r}")
    value = int(value)
    if not minimum <= value <= maximum:
        raise InvalidMessage(name, f"{value} is outside [{minimum}, {maximum}]")
    _set(obj, name, value)


def _float32(obj: Any, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidMessage(name, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InvalidMessage(name, f"{value} is not finite")
    try:
        rounded = _FLOAT32.unpack(_FLOAT32.pack(value))[0]
    except OverflowError:
        raise InvalidMessage(name, f"{value} is outside the float32 range") from None
    _set(obj, name, rounded)


def _enum(obj: Any, name: str, kind: type[IntEnum]) -> None:
    value = getattr(obj, name)
    try:
        _set(obj, name, kind(value))
    except (ValueError, TypeError):
        allowed = ", ".join(f"{m.value}={m.name}" for m in kind)
        raise InvalidMessage(name, f"{value!r} is not a {kind.__name__} ({allowed})") from None


@dataclass(frozen=True)
class VehicleState:
    """Vehicle to controller: the measured state, only at trigger times and mode changes.

    time_ms : uint32, vehicle clock, ms since the run's epoch.
    x_m, y_m : position, world frame, metres (float32 on the wire).
    heading_rad : heading, world frame, radians (float32 on the wire).
    mode, reason : what the vehicle is doing, and why it sent this state.
    trajectory_id : uint16, the trajectory being executed; 0 = none.
    """

    time_ms: int
    x_m: float
    y_m: float
    heading_rad: float
    mode: Mode
    reason: Reason
    trajectory_id: int

    def __post_init__(self) -> None:
        _uint(self, "time_ms", _UINT32)
        for name in ("x_m", "y_m", "heading_rad"):
            _float32(self, name)
        _enum(self, "mode", Mode)
        _enum(self, "reason", Reason)
        _uint(self, "trajectory_id", _UINT16)


@dataclass(frozen=True)
class InputTrajectory:
    """Controller to vehicle: quantized inputs for [start_ms, next_trigger_ms) and t_{n+1}.

    trajectory_id : uint16 in 1..65535 (0 is reserved for "none").
    start_ms : uint32, t_n, the time of the first input sample.
    period_ms : uint16 > 0, time between samples; sample k applies from start_ms + k*period_ms.
    next_trigger_ms : uint32, t_{n+1}. Rule: start_ms < next_trigger_ms <= start_ms +
        count*period_ms when count > 0 (the vehicle never runs past its inputs before it asks
        again); next_trigger_ms == start_ms when count == 0.
    flags : TrajectoryFlags.
    event_threshold_cm : uint16, the event-check threshold; 0 = none.
    codes : int8 codes, sample-major [mu0, nu0, om0, mu1, ...], each in [-127, 127], length
        3*count with count <= MAX_SAMPLES_PER_FRAME (see :func:`protocol.quantize`).
    """

    trajectory_id: int
    start_ms: int
    period_ms: int
    next_trigger_ms: int
    flags: TrajectoryFlags
    event_threshold_cm: int
    codes: tuple[int, ...]

    @property
    def count(self) -> int:
        """Number of input samples (codes come in threes)."""
        return len(self.codes) // 3

    def __post_init__(self) -> None:
        _uint(self, "trajectory_id", _UINT16, minimum=1)
        _uint(self, "start_ms", _UINT32)
        _uint(self, "period_ms", _UINT16, minimum=1)
        _uint(self, "next_trigger_ms", _UINT32)
        _uint(self, "event_threshold_cm", _UINT16)
        flags = self.flags
        if isinstance(flags, bool) or not isinstance(flags, numbers.Integral):
            raise InvalidMessage("flags", f"expected TrajectoryFlags, got {flags!r}")
        if int(flags) & ~_ALL_FLAGS:
            raise InvalidMessage("flags", f"unknown bits in 0x{int(flags):02x}")
        _set(self, "flags", TrajectoryFlags(int(flags)))
        self._check_codes()
        self._check_times()

    def _check_codes(self) -> None:
        try:
            codes = tuple(self.codes)
        except TypeError:
            raise InvalidMessage("codes", f"expected a sequence of ints, got {self.codes!r}"
                                 ) from None
        if len(codes) % 3:
            raise InvalidMessage("codes", f"length {len(codes)} is not a multiple of 3")
        if len(codes) // 3 > MAX_SAMPLES_PER_FRAME:
            raise TrajectoryTooLong(len(codes) // 3, MAX_SAMPLES_PER_FRAME)
        if codes and not all(type(c) is int for c in codes):  # numpy ints and such
            for i, code in enumerate(codes):
                if isinstance(code, bool) or not isinstance(code, numbers.Integral):
                    raise InvalidMessage(f"codes[{i}]", f"expected an integer, got {code!r}")
            codes = tuple(int(c) for c in codes)
        if codes and not -CODE_MAX <= min(codes) <= max(codes) <= CODE_MAX:
            i = next(i for i, c in enumerate(codes) if not -CODE_MAX <= c <= CODE_MAX)
            raise InvalidMessage(f"codes[{i}]", f"{codes[i]} is outside [-127, 127]")
        _set(self, "codes", codes)

    def _check_times(self) -> None:
        end_ms = self.start_ms + self.count * self.period_ms
        if self.count == 0:
            if self.next_trigger_ms != self.start_ms:
                raise InvalidMessage(
                    "next_trigger_ms",
                    f"{self.next_trigger_ms} must equal start_ms {self.start_ms} when count is 0",
                )
        elif not self.start_ms < self.next_trigger_ms <= end_ms:
            raise InvalidMessage(
                "next_trigger_ms",
                f"{self.next_trigger_ms} is outside (start_ms, start_ms + count*period_ms]"
                f" = ({self.start_ms}, {end_ms}]",
            )


@dataclass(frozen=True)
class VehicleStatus:
    """Vehicle to controller and recorder: counters, at mode changes and at the end of a run.

    time_ms : uint32, vehicle clock, ms since the run's epoch.
    mode, reason : as in :class:`VehicleState`.
    samples : uint32, samples simulated so far.
    dry_samples : uint32, samples at which the buffer had no input for "now".
    refused_frames : uint32, frames the vehicle's codec refused.
    trajectories_accepted : uint16, trajectories put in the buffer.
    trajectories_ignored : uint16, trajectories ignored as duplicate or stale.
    """

    time_ms: int
    mode: Mode
    reason: Reason
    samples: int
    dry_samples: int
    refused_frames: int
    trajectories_accepted: int
    trajectories_ignored: int

    def __post_init__(self) -> None:
        _uint(self, "time_ms", _UINT32)
        _enum(self, "mode", Mode)
        _enum(self, "reason", Reason)
        for name in ("samples", "dry_samples", "refused_frames"):
            _uint(self, name, _UINT32)
        for name in ("trajectories_accepted", "trajectories_ignored"):
            _uint(self, name, _UINT16)


Message: TypeAlias = VehicleState | InputTrajectory | VehicleStatus
