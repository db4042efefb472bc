"""Read a recording back: raw frames in log-time order, the metadata record, the summary.

A finished file is read through its summary (the ``mcap`` seeking reader). A file whose writer
was killed has no summary and ends in a torn record; it is read linearly and the messages up to
the last whole chunk are returned, with ``complete = False``.
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from logs.channels import MESSAGE_ENCODING, TO_CONTROLLER, TO_VEHICLE, decode_frame, direction
from protocol import Message as ProtocolMessage

__all__ = ["Frame", "Recording", "RecordingError", "read_recording"]


class RecordingError(ValueError):
    """The file is not an MCAP recording this package can read."""


@dataclass(frozen=True)
class Frame:
    """One raw sample as recorded.

    key : the Zenoh key (the channel's topic).
    log_time_ns : receipt at the recorder, ns since the Unix epoch.
    publish_time_ns : the sample's Zenoh timestamp (the publisher's clock), ns since the epoch.
    sequence : per-key count at the recorder, from 0.
    data : the payload, byte for byte (one MAVLink 2 frame).
    """

    key: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    @property
    def direction(self) -> str:
        return direction(self.key)

    def decode(self) -> ProtocolMessage | None:
        """The message in the frame (signature not verified), or None."""
        return decode_frame(self.data)


@dataclass
class Recording:
    """What one MCAP file holds.

    frames : raw frames of every ``mavlink2`` channel, in log-time order.
    mirrors : messages on the JSON mirror channels, per topic.
    views : messages on the Foxglove view channels (logs.foxglove), per topic.
    metadata : the ``stmpc`` metadata record (scenario, policy, seed, versions, ...).
    statistics : the summary's Statistics record; None for a file that was not finished.
    complete : False if the file ends without a footer (its writer was killed).
    """

    path: Path
    frames: list[Frame] = field(default_factory=list)
    mirrors: Counter[str] = field(default_factory=Counter)
    views: Counter[str] = field(default_factory=Counter)
    metadata: dict[str, str] = field(default_factory=dict)
    channels: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[int, str] = field(default_factory=dict)  # channel id -> topic
    statistics: Statistics | None = None
    complete: bool = True

    def statistics_match(self) -> bool | None:
        """Whether the summary's Statistics (message count, per channel) agree with the
        messages read; None for a file without a summary."""
        st = self.statistics
        if st is None:
            return None
        counted = Counter(f.key for f in self.frames) + self.mirrors + self.views
        per_channel = {cid: st.channel_message_counts.get(cid, 0) for cid in self.topics}
        return (st.message_count == sum(counted.values())
                and all(counted[self.topics[cid]] == n for cid, n in per_channel.items()))

    def raw_keys(self) -> list[str]:
        """The keys that carried a raw frame, sorted."""
        return sorted({f.key for f in self.frames})

    def frames_on(self, suffix: str) -> list[Frame]:
        """Frames whose key ends with ``/suffix`` (e.g. "state"), in log-time order."""
        return [f for f in self.frames if f.key.rsplit("/", 1)[-1] == suffix]

    def count(self, dir_: str) -> int:
        return sum(1 for f in self.frames if f.direction == dir_)

    def bytes(self, dir_: str | None = None) -> int:
        """Sum of raw payload lengths, in one direction or (None) both."""
        if dir_ is None:
            return sum(len(f.data) for f in self.frames if f.direction in (TO_VEHICLE,
                                                                           TO_CONTROLLER))
        return sum(len(f.data) for f in self.frames if f.direction == dir_)

    def scenario_toml(self) -> str | None:
        return self.metadata.get("scenario_toml")

    def versions(self) -> dict[str, Any]:
        text = self.metadata.get("versions")
        return json.loads(text) if text else {}


def read_recording(path: str | Path) -> Recording:
    """Read ``path``; raises RecordingError if it is not an MCAP file at all."""
    p = Path(path)
    with p.open("rb") as f:
        if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{p}: not an MCAP file (no magic)")
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, StopIteration, ValueError, OSError, struct.error):
            summary = None
        if summary is not None:
            rec = Recording(p, statistics=summary.statistics)
            for channel in summary.channels.values():
                rec.channels[channel.topic] = _channel_info(channel)
                rec.topics[channel.id] = channel.topic
            for _, channel, message in reader.iter_messages(log_time_order=True):
                _add(rec, channel, message)
            for meta in reader.iter_metadata():
                if meta.name == "stmpc":
                    rec.metadata = dict(meta.metadata)
            return rec
        f.seek(0)
        return _read_linear(p, f)


def _read_linear(path: Path, f: Any) -> Recording:
    """The recovery path: every whole record up to where the file breaks off."""
    rec = Recording(path, complete=False)
    channels: dict[int, Channel] = {}
    messages: list[tuple[Channel, Message]] = []
    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Schema):
                continue
            if isinstance(record, Channel):
                channels[record.id] = record
                rec.channels[record.topic] = _channel_info(record)
                rec.topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                messages.append((channels[record.channel_id], record))
            elif isinstance(record, Metadata) and record.name == "stmpc":
                rec.metadata = dict(record.metadata)
            elif isinstance(record, Footer):
                rec.complete = True
    except (McapError, struct.error):
        pass  # the torn tail: a record cut short (EndOfFile) or its opcode/length cut short
    messages.sort(key=lambda cm: cm[1].log_time)
    for channel, message in messages:
        _add(rec, channel, message)
    return rec


def _channel_info(channel: Channel) -> dict[str, str]:
    return {"message_encoding": channel.message_encoding, **dict(channel.metadata)}


def _add(rec: Recording, channel: Channel, message: Message) -> None:
    if channel.message_encoding == MESSAGE_ENCODING:
        rec.frames.append(Frame(channel.topic, message.log_time, message.publish_time,
                                message.sequence, bytes(message.data)))
    elif channel.message_encoding == "json":
        rec.mirrors[channel.topic] += 1
    else:
        rec.views[channel.topic] += 1
