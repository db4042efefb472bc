"""The recorder process (`stmpc record`): every sample on ``stmpc/**`` into one MCAP file.

One Zenoh session, one subscriber, one :class:`logs.writer.McapLog`. Each sample's payload is
written byte for byte with ``log_time`` = receipt (wall clock, ns) and ``publish_time`` = the
sample's Zenoh timestamp (the publishers attach one), else the receipt time.

With ``until_vehicle_leaves`` it stops by itself: when the vehicle's liveliness token
(``stmpc/<vehicle>/alive/vehicle``) goes away after having been seen, and then the controller's
too (it leaves when the vehicle does, after its last trajectory), or ``linger_s`` later;
then, once no sample has come for ``quiet_s``. Frames from the two nodes come over different
links, and a token's removal may overtake data on its own link (see :func:`_wait`).

Rule: no key ever reaches a log, and the recorder holds none that signs. Given a verify key
(``key_path``: a controller's public key, ``stmpc keygen --verify-key``), it records a frame on
its key once a controller attested it (:mod:`logs.verdict`), else on
``<key>/refused/<reason>``, so `stmpc report` counts only attested frames; the metadata says
whether it did (``verified``). Without a key nothing is verified, and the report says so.

Rule: what a stranger sends costs a bounded amount (:class:`RefusedFrames`). A refused frame
is counted per reason; only the first :data:`SAMPLES_PER_REASON` of each reason are kept in the
file, each cut to :data:`SAMPLE_BYTES`; the counts go to the summary and, when the file is
finished, to the metadata record ``stmpc_refused``. A payload longer than any MAVLink 2 frame
(:data:`MAX_FRAME_BYTES`) is refused as ``too_long`` before it is copied or decoded, with or
without a key. So six 100 MB puts cost a few hundred bytes of file, not 600 MB.

Rule: the end is the vehicle's, never the silence of the bus. Only a frame that counts (attested
given the key; without one, any frame that is not refused) moves the drain's clock, and the
drain after both nodes left lasts at most :data:`DRAIN_MAX_S`: keyless traffic at any rate
cannot keep the recorder alive.

Rules: the session's close never raises (a frozen peer makes Zenoh's close time out);
the recorder outlives a vehicle that freezes (its token comes back, the recording goes on).
"""

from __future__ import annotations

import json
import platform
import queue
import sys
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from stmpc.bus.transport import Keys, TransportOptions, close_quietly, zenoh_config
from stmpc.logs.reader import REFUSED_METADATA
from stmpc.logs.verdict import HOLD_S, Judge, Release, refused_key, split_refused
from stmpc.logs.writer import McapLog

__all__ = ["MAX_FRAME_BYTES", "REFUSED_METADATA", "SUBSCRIBE_KEY", "RefusedFrames",
           "recorder_alive_key", "recording_metadata", "run_recorder"]

SUBSCRIBE_KEY = "stmpc/**"
# MAVLink 2's longest frame: 10 header + 255 payload + 2 CRC + 13 signature bytes
MAX_FRAME_BYTES = 280
SAMPLES_PER_REASON = 8
SAMPLE_BYTES = MAX_FRAME_BYTES
DRAIN_MAX_S = 2.0


class RefusedFrames:
    """Counts of refused frames per reason, and which of them are kept as a sample.

    :meth:`keep` says whether the next refused frame of ``reason`` goes to the file (the
    first :data:`SAMPLES_PER_REASON` do); :meth:`metadata` is what the file's
    ``stmpc_refused`` record says: ``{reason: "count kept"}`` for every reason.
    """

    def __init__(self, per_reason: int = SAMPLES_PER_REASON) -> None:
        self.per_reason = per_reason
        self.counts: dict[str, int] = {}
        self.kept: dict[str, int] = {}

    def keep(self, reason: str) -> bool:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        if self.kept.get(reason, 0) >= self.per_reason:
            return False
        self.kept[reason] = self.kept.get(reason, 0) + 1
        return True

    def metadata(self) -> dict[str, str]:
        return {r: f"{n} {self.kept.get(r, 0)}" for r, n in sorted(self.counts.items())}


def recorder_alive_key(keys: Keys) -> str:
    """The recorder's liveliness token: seen by others once its subscriber is declared."""
    return f"stmpc/{keys.vehicle_id}/alive/recorder"


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _scenario_text(name_or_path: str) -> str | None:
    """The TOML of a scenario, resolved as :func:`model.scenario.load_scenario` does."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path.read_text() if path.is_file() else None
    res = resources.files("stmpc.model.scenarios").joinpath(f"{name_or_path}.toml")
    return res.read_text() if res.is_file() else None


def recording_metadata(scenario: str | None, policy: str | None, seed: int | None,
                       keys: Keys) -> dict[str, str]:
    """The ``stmpc`` metadata record: what was run, and with which versions.

    The scenario's TOML is kept whole, so ``replay --verify`` needs nothing but the file.
    """
    meta = {
        "scenario": scenario or "",
        "policy": policy or "",
        "seed": "" if seed is None else str(seed),
        "vehicle_id": keys.vehicle_id,
        "key_expr": SUBSCRIBE_KEY,
        "started_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
        "signing": "frames are stored as sent (signed); no signing key is ever recorded",
        "versions": json.dumps({
            "stmpc": _version("stmpc"),
            "eclipse-zenoh": _version("eclipse-zenoh"),
            "pymavlink": _version("pymavlink"),
            "mcap": _version("mcap"),
            "python": platform.python_version(),
        }),
    }
    text = _scenario_text(scenario) if scenario else None
    if text is not None:
        import tomllib

        from stmpc.model.scenario import parse_scenario

        s = parse_scenario(tomllib.loads(text))
        meta["scenario_toml"] = text
        meta["samples"] = str(s.run.samples)
        meta["sample_period_s"] = repr(s.run.sample_period_s)
    return meta


def _box(meta: dict[str, str]) -> np.ndarray | None:
    text = meta.get("scenario_toml")
    if not text:
        return None
    import tomllib

    from stmpc.model.scenario import parse_scenario

    return parse_scenario(tomllib.loads(text)).limits.box


def publish_time_ns(sample: Any) -> int | None:
    """The sample's Zenoh timestamp in ns since the Unix epoch, or None if it has none."""
    ts = sample.timestamp
    if ts is None:
        return None
    as_ntp64 = getattr(ts, "get_time_as_ntp64", None)
    if as_ntp64 is not None:
        return int(as_ntp64().as_nanos())  # NTP64 here counts from the Unix epoch
    return int(ts.get_time().timestamp() * 1_000_000_000)  # datetime: microseconds only


def run_recorder(path: str | Path, transport: TransportOptions, keys: Keys, *,
                 meta: dict[str, str], until_vehicle_leaves: bool = False,
                 stop: threading.Event | None = None, ready: threading.Event | None = None,
                 max_unflushed_s: float = 0.5, linger_s: float = 2.0, quiet_s: float = 0.2,
                 key_path: str | None = None, grace_s: float = 30.0,
                 overwrite: bool = True) -> dict[str, Any]:
    """Record until ``stop`` is set (`stmpc record` sets it on SIGINT and SIGTERM), or the
    vehicle leaves, or KeyboardInterrupt; the file is finished in every case.

    Returns the recorder's summary: per-key messages and bytes, bytes per direction, path.
    """
    import zenoh

    from stmpc.protocol.attest import Verifier, load_verify_keys

    stop = stop or threading.Event()
    inbox: queue.Queue[tuple[str, bool]] = queue.Queue()
    last_sample = [time.monotonic()]  # the last frame that counts (see module doc)
    refused = RefusedFrames()
    refused_lock = threading.Lock()  # Zenoh calls back from several threads
    verify_keys = load_verify_keys(key_path) if key_path else []
    judge = Judge(Verifier(verify_keys)) if key_path else None
    meta = {**meta, "verified": "attestations" if judge else "",
            "verify_keys": ",".join(k.hex() for k in verify_keys)}

    with McapLog(path, metadata=meta, box=_box(meta), max_unflushed_s=max_unflushed_s,
                 overwrite=overwrite) as log:

        def write(r: Release) -> None:
            """A decided frame: counted (and sampled) if refused, else recorded."""
            split = split_refused(r.key)
            if split is not None:
                with refused_lock:
                    kept = refused.keep(split[1])
                if kept:
                    log.write(r.key, r.data[:SAMPLE_BYTES], r.log_time_ns, r.publish_time_ns)
                return
            log.write(r.key, r.data, r.log_time_ns, r.publish_time_ns)
            last_sample[0] = time.monotonic()
            if until_vehicle_leaves and r.key == keys.status and _is_end(r.data):
                inbox.put(("end", True))  # a counted END status (attested, given the key)

        def on_sample(sample: Any) -> None:
            log_time = time.time_ns()
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if len(sample.payload) > MAX_FRAME_BYTES:  # never copied, never decoded
                write(Release(refused_key(str(sample.key_expr), "too_long"), b"", log_time,
                              publish_time_ns(sample)))
                return
            here = Release(str(sample.key_expr), sample.payload.to_bytes(), log_time,
                           publish_time_ns(sample))
            for r in (judge.offer(*here) if judge is not None else [here]):
                write(r)

        released = threading.Event()  # the judge's expiry loop is over

        def expire() -> None:  # frames whose attestation never came: recorded as refused
            assert judge is not None
            while not released.is_set():
                due = judge.next_due()
                judge.wait_change(None if due is None else max(0.0, due - time.monotonic()))
                for r in judge.expired():
                    write(r)

        expirer = threading.Thread(target=expire, daemon=True, name="recorder-judge")
        if judge is not None:
            expirer.start()

        def on_alive(who: str) -> Any:
            def callback(sample: Any) -> None:
                inbox.put((who, sample.kind == zenoh.SampleKind.PUT))
            return callback

        session = zenoh.open(zenoh_config(transport))
        try:
            session.declare_subscriber(SUBSCRIBE_KEY, on_sample)
            if until_vehicle_leaves:
                live = session.liveliness()
                live.declare_subscriber(keys.vehicle_alive, on_alive("vehicle"), history=True)
                live.declare_subscriber(keys.controller_alive, on_alive("controller"),
                                        history=True)
                live.declare_subscriber(keys.vehicle_ended, lambda smp: inbox.put(
                    ("ended", True)) if smp.kind == zenoh.SampleKind.PUT else None)
            token = session.liveliness().declare_token(recorder_alive_key(keys))
            def relay_stop() -> None:
                stop.wait()
                inbox.put(("stop", True))

            threading.Thread(target=relay_stop, daemon=True, name="recorder-stop").start()
            ready = ready or threading.Event()
            if not until_vehicle_leaves:
                ready.set()
            try:
                interrupted = _wait(inbox, linger_s, ready, lambda: last_sample[0], quiet_s,
                                    grace_s)
            except KeyboardInterrupt:  # SIGINT in a caller that keeps Python's default
                interrupted = True
            try:
                token.undeclare()  # type: ignore[no-untyped-call]
            except Exception as exc:  # noqa: BLE001 - a session in trouble: close says why
                print(f"stmpc record: {exc}", file=sys.stderr)
        finally:
            if judge is not None:
                judge.wait_pending(min(HOLD_S, 2.0))  # attestations still on their way
                released.set()
                judge.wake()
                expirer.join(timeout=5.0)
            close_quietly(session)
        if judge is not None:
            for r in judge.expired(final=True):
                write(r)
        if refused.counts:
            log.add_metadata(REFUSED_METADATA, refused.metadata())
        log.finish()
        out = {**log.stats(), "interrupted": interrupted}
        if judge is not None:
            out["verified"] = judge.verified
        out["refused"] = dict(refused.counts)
        out["refused_kept"] = dict(refused.kept)
        return out


def _is_end(frame: bytes) -> bool:
    from stmpc.logs.channels import decode_frame
    from stmpc.protocol import Reason, VehicleStatus

    msg = decode_frame(frame)
    return isinstance(msg, VehicleStatus) and msg.reason == Reason.END


def _wait(inbox: queue.Queue[tuple[str, bool]], linger_s: float, ready: threading.Event,
          last_sample_at: Callable[[], float], quiet_s: float, grace_s: float = 30.0,
          drain_max_s: float = DRAIN_MAX_S) -> bool:
    """Block until told to stop (returns True), or until the vehicle has come and gone
    (see module doc; returns False).

    ``ready`` is set when the vehicle is first seen: then this session is connected to it, and
    its subscriber is declared there, before the vehicle can publish anything.

    Rule: a vehicle whose token goes away before its END status (frozen, cut off) may come
    back: while the controller waits for it, wait too, up to ``grace_s`` (not ``linger_s``).

    Rule: once both nodes are gone, wait until no frame that counts has arrived for
    ``quiet_s``, and at most ``drain_max_s``: the removal of a token can overtake data
    published before it on the same link (seen with zenoh 1.10: a few of 200 frames put just
    before ``undeclare`` arrive after the DELETE), and a stranger's traffic must not hold the
    end off.

    Rule: once the ended token is seen (the vehicle declares it after its END status is out)
    and the END has not yet counted, wait for it up to ``drain_max_s``, not ``quiet_s``: the
    END's attestation can come later than the quiet window (seen beside four busy loops: a
    recording with no END, so nothing to audit). A stranger's ended token costs at most that.
    """
    vehicle_seen = False
    ended = False  # END status or the ended token: linger_s, not grace_s, once it left
    over = False  # the END status itself
    controller_alive = False
    left_at: float | None = None
    done = False
    done_at = 0.0
    while True:
        timeout: float | None
        if done:
            now = time.monotonic()
            done_at = done_at or now
            quiet = quiet_s - (now - last_sample_at())
            if ended and not over:  # the vehicle said it ended: its END status is due (its
                quiet = drain_max_s  # data or attestation can trail the token under load)
            timeout = min(quiet, done_at + drain_max_s - now)
            if timeout <= 0:
                return False
        elif left_at is not None:
            timeout = max(0.0, left_at + (linger_s if ended else grace_s) - time.monotonic())
        else:
            timeout = None
        try:
            who, alive = inbox.get(timeout=timeout)
        except queue.Empty:
            done = True  # the controller stayed (linger over), or the quiet check again
            continue
        if who == "stop":
            return True
        if who == "ended":
            ended = True  # a token (anyone's): it shortens the wait, it ends nothing alone
        if who == "end" and not over:
            # the vehicle's END status: the run is over, tokens seen from now on (anyone's)
            # do not hold the end off
            ended = over = True
            left_at = left_at if left_at is not None else time.monotonic()
        if who == "vehicle" and not over:
            if alive:
                vehicle_seen, left_at = True, None
                ready.set()
            elif vehicle_seen:
                left_at = time.monotonic()
        if who == "controller":
            controller_alive = alive
        if left_at is not None and not controller_alive:
            done = True  # both gone (a controller waits for a vehicle that may come back)
