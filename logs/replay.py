"""Replay a recording onto the bus, or verify the controller against it.

:func:`replay` re-publishes every raw frame on its key, byte for byte, in the order and with
the spacing of the recorder's clock (``log_time``), scaled by ``speed``, or as fast as
possible. Rule: only the recorder's own clock is trusted for timing. ``publish_time``
is whatever Zenoh timestamp the publisher attached (any peer may attach one from 1970), so a
single sample could make a replay wait for decades; and a file whose log times are absurd
(before 2015, in the future, or spanning more than :data:`MAX_SPAN_S`) is refused with
:class:`AbsurdTimes` before anything is published. Frames the recorder refused
(``<key>/refused/<reason>``) are not replayed.

:func:`verify_recording` needs no network. It re-runs a fresh :class:`controller.Controller`
(scenario and policy from the metadata record) on the recorded states, in order, as the
controller node would (the codec's replay check, the range check, a repeated request answered
once, a fresh controller per run), and compares each answer it makes with the recorded answer
to the same request (``run_id``, ``request_id``): trajectory id, trigger times and flags equal,
codes within ±1 (one quantization step: a solver on another machine may round the other way).
A recording without request ids is paired by rank. What the recording shows only through when
frames came is named (:class:`Timing`), not called a difference: a state the controller never
answered (no trajectory id spent on it: it coalesced the states that came while it was busy),
an answer lost on the link (its id spent, the vehicle never ran it). A fleet recording (several
``stmpc/<id>/...`` vehicles) is verified per vehicle (:func:`verify_vehicles`), as the fleet
controller keeps one Controller per vehicle. A damaged recording
(:attr:`logs.reader.Recording.damage`) is not verified: what is left of it would blame the
controller for the file's damage.
"""

from __future__ import annotations

import bisect
import threading
import time
import tomllib
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

from stmpc.bus.transport import TransportOptions, quiet_session, zenoh_config
from stmpc.logs.reader import Frame, Recording
from stmpc.protocol import InputTrajectory, Mode, Reason, VehicleState

__all__ = ["CODE_TOLERANCE", "AbsurdTimes", "Difference", "FleetVerifyResult", "Timing",
           "VerifyResult", "check_log_times", "recorded_vehicles", "replay",
           "verify_recording", "verify_vehicles"]

CODE_TOLERANCE = 1  # codes: one quantization step
MAX_SPAN_S = 7 * 86400.0  # a week of recording, at most
_EPOCH_2015_NS = 1_420_070_400 * 10**9


class AbsurdTimes(ValueError):
    """The recording's log times cannot be replayed (one line says why)."""


def check_log_times(rec: Recording, now_ns: int | None = None) -> None:
    """Raise :class:`AbsurdTimes` unless every log time is after 2015, at most a day ahead
    of this host's clock, and the whole span at most :data:`MAX_SPAN_S`."""
    if not rec.frames:
        return
    now_ns = time.time_ns() if now_ns is None else now_ns
    times = [f.log_time_ns for f in rec.frames]
    first, last = min(times), max(times)
    if first < _EPOCH_2015_NS:
        raise AbsurdTimes(f"{rec.path}: a log time is before 2015 ({first} ns); not replayed")
    if last > now_ns + 86400 * 10**9:
        raise AbsurdTimes(f"{rec.path}: a log time is more than a day in the future; "
                          "not replayed")
    if (last - first) / 1e9 > MAX_SPAN_S:
        raise AbsurdTimes(f"{rec.path}: log times span {(last - first) / 86400e9:.1f} days "
                          f"(at most {MAX_SPAN_S / 86400:g}); not replayed")


# -- replay onto the bus -------------------------------------------------------------------

def replay(rec: Recording, transport: TransportOptions, *, speed: float | None = 1.0,
           wait_subscribers_s: float = 5.0, stop: threading.Event | None = None
           ) -> dict[str, Any]:
    """Publish the recording's raw frames on their keys; returns what was published.

    speed : time scale (2.0 = twice as fast); None = as fast as possible.
    wait_subscribers_s : wait up to this long for a subscriber to match one of the keys, so
        the first frames are not published into the void.
    """
    import zenoh

    if speed is not None and speed <= 0:
        raise ValueError("speed must be > 0 (or None for as fast as possible)")
    stop = stop or threading.Event()
    check_log_times(rec)
    from stmpc.logs.verdict import split_refused

    frames = sorted((f for f in rec.frames if split_refused(f.key) is None),
                    key=lambda f: (f.log_time_ns, f.sequence))
    keys = sorted({f.key for f in frames})
    published = 0
    with quiet_session(zenoh_config(transport)) as session:
        matched = threading.Event()
        pubs: dict[str, Any] = {}
        listeners = []
        for key in keys:
            # BLOCK: under CPU load Zenoh's DROP gives up on a frame after 1 ms in the queue
            pub = pubs[key] = session.declare_publisher(
                key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            listeners.append(pub.declare_matching_listener(
                lambda status: matched.set() if _matching(status) else None))
            if _matching(pub.matching_status):
                matched.set()
        matched.wait(wait_subscribers_s)
        t0 = time.monotonic()
        base = frames[0].log_time_ns if frames else 0
        for f in frames:
            if speed is not None:
                due = t0 + (f.log_time_ns - base) / 1e9 / speed
                if stop.wait(max(0.0, due - time.monotonic())):
                    break  # told to stop while waiting for this frame's time
            elif stop.is_set():
                break
            pubs[f.key].put(f.data, timestamp=session.new_timestamp())
            published += 1
        wall_s = time.monotonic() - t0
    return {"published": published, "frames": len(frames), "keys": keys,
            "wall_s": wall_s, "subscriber_matched": matched.is_set(), "speed": speed,
            "interrupted": stop.is_set()}


def _matching(status: Any) -> bool:
    # zenoh 1.x returns a MatchingStatus (its stubs say bool, and it is always truthy)
    return bool(getattr(status, "matching", status))


# -- verify the controller on the recorded states ------------------------------------------

@dataclass(frozen=True)
class Difference:
    """The first place the recomputed decisions leave the recording.

    time_ms : the vehicle time (ms) of the state the controller answered.
    index : rank of the trajectory (0 = the first one sent).
    field : the field that differs ("next_trigger_ms", "codes[7]", "trajectory", ...).
    """

    time_ms: int
    index: int
    field: str
    recorded: Any
    recomputed: Any

    def describe(self) -> str:
        return (f"t = {self.time_ms / 1000:g} s (trajectory #{self.index}): {self.field} "
                f"recorded {self.recorded!r}, recomputed {self.recomputed!r}")


@dataclass(frozen=True)
class Timing:
    """A decision the recording holds only through when frames came, named, not judged.

    time_ms, request_id : the state (trigger) it concerns.
    field : what was decided ("answered request": whether that state was answered at all;
        "answer": the answer sent and not recorded).
    why : one sentence.
    """

    time_ms: int
    request_id: int
    field: str
    why: str

    def describe(self) -> str:
        return f"timing: t = {self.time_ms / 1000:g} s, {self.field}: {self.why}"


@dataclass
class VerifyResult:
    """One vehicle's verification (``vehicle``: its id; None when the frames were not split)."""

    ok: bool
    scenario: str
    policy: str
    lead_ms: int
    states: int
    trajectories_recorded: int
    trajectories_recomputed: int
    compared: int
    max_code_diff: int
    complete_recording: bool
    difference: Difference | None = None
    notes: list[str] = field(default_factory=list)
    vehicle: str | None = None
    timing: list[Timing] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["difference"] = asdict(self.difference) if self.difference else None
        return out

    def verdict(self) -> str:
        """The last line: OK only for a result that exits 0."""
        if self.difference is not None:
            return "DIFFERENT: " + self.difference.describe()
        if not self.compared:
            return "NOT VERIFIED: no trajectory was compared"
        if self.timing:
            return (f"OK: same decisions ({len(self.timing)} of them depended on when frames "
                    "came: named above)")
        return "OK: same decisions"

    def describe(self) -> str:
        head = (f"replay --verify: policy {self.policy}, scenario {self.scenario}, "
                f"{self.states} states, {self.compared} trajectories compared "
                f"(recorded {self.trajectories_recorded}, recomputed "
                f"{self.trajectories_recomputed}), max code difference {self.max_code_diff}")
        if self.vehicle is not None:
            head = head.replace("replay --verify:", f"replay --verify: vehicle {self.vehicle},", 1)
        return "\n".join([head, *self.notes, *(t.describe() for t in self.timing),
                          self.verdict()])


@dataclass
class FleetVerifyResult:
    """Each vehicle of a fleet recording verified on its own (``results``: per vehicle id)."""

    results: dict[str, VerifyResult]

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results.values())

    def total(self, name: str) -> int:
        return sum(getattr(r, name) for r in self.results.values())

    @property
    def compared(self) -> int:
        return self.total("compared")

    @property
    def states(self) -> int:
        return self.total("states")

    def first_difference(self) -> tuple[str, Difference] | None:
        for vid, r in self.results.items():
            if r.difference is not None:
                return vid, r.difference
        return None

    def to_dict(self) -> dict[str, Any]:
        one = next(iter(self.results.values()))
        first = self.first_difference()
        return {
            "ok": self.ok, "scenario": one.scenario, "policy": one.policy,
            "vehicles": {vid: r.to_dict() for vid, r in self.results.items()},
            **{name: self.total(name) for name in (
                "states", "trajectories_recorded", "trajectories_recomputed", "compared")},
            "max_code_diff": max(r.max_code_diff for r in self.results.values()),
            "complete_recording": one.complete_recording,
            "difference": {"vehicle": first[0], **asdict(first[1])} if first else None,
            "timing": [{"vehicle": vid, **asdict(t)} for vid, r in self.results.items()
                       for t in r.timing],
        }

    def describe(self) -> str:
        lines = [r.describe() for r in self.results.values()]
        n = len(self.results)
        differ = sum(r.difference is not None for r in self.results.values())
        timing = sum(len(r.timing) for r in self.results.values())
        lines.append(f"replay --verify: {n} vehicles, " + (
            f"DIFFERENT for {differ} of {n}" if differ else
            "OK: same decisions for each" + (f" ({timing} depended on when frames came: "
                                             "named above)" if timing else "")
            if self.ok else
            f"NOT VERIFIED for {sum(not r.ok for r in self.results.values())} of {n}"))
        return "\n".join(lines)


def recorded_vehicles(rec: Recording) -> list[str]:
    """The vehicle ids (``stmpc/<id>/state`` and ``.../trajectory`` keys) in ``rec``, sorted."""
    from stmpc.logs.report import vehicle_of
    from stmpc.logs.verdict import split_refused

    return sorted({vehicle_of(f.key) for f in rec.frames
                   if f.key.rsplit("/", 1)[-1] in ("state", "trajectory")
                   and split_refused(f.key) is None and vehicle_of(f.key)})


def verify_vehicles(rec: Recording, vehicle: str | None = None) -> FleetVerifyResult:
    """Verify each vehicle of ``rec`` (only ``vehicle`` if given) against a controller of its
    own; ValueError if ``vehicle`` is not in the recording."""
    vehicles = recorded_vehicles(rec)
    if vehicle is not None:
        if vehicle not in vehicles:
            raise ValueError(f"no vehicle {vehicle!r} in the recording (it holds "
                             f"{', '.join(vehicles) or 'none'})")
        vehicles = [vehicle]
    return FleetVerifyResult({vid: verify_recording(rec, vid) for vid in vehicles})


def _scenario_of(rec: Recording) -> Any:
    """The embedded scenario, else a preset by name; never a file the recording names."""
    import re
    from importlib import resources

    from stmpc.model.scenario import load_scenario, parse_scenario

    text = rec.scenario_toml()
    if text:
        return parse_scenario(tomllib.loads(text))
    name = rec.metadata.get("scenario")
    if not name:
        raise ValueError(f"{rec.path}: no scenario in the metadata record; cannot verify")
    if not (re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name)
            and resources.files("stmpc.model.scenarios").joinpath(f"{name}.toml").is_file()):
        raise ValueError(f"{rec.path}: the recording names scenario {name!r}, which is not a "
                         "preset and not embedded; a recording never makes us read a file")
    return load_scenario(name)


def _fresh_states(rec: Recording) -> list[tuple[Frame, VehicleState]]:
    """Recorded states (with their frames) in order, less the frames the controller's codec
    would refuse as replays (a signing timestamp not after the last on its stream)."""
    from stmpc.logs.channels import frame_info

    last: dict[tuple[int, int, int], int] = {}
    out: list[tuple[Frame, VehicleState]] = []
    for f in rec.frames_on("state"):
        msg = f.decode()
        if not isinstance(msg, VehicleState):
            continue
        info = frame_info(f.data)
        if info is not None and info.signing_timestamp is not None:
            prev = last.get(info.stream)
            if prev is not None and info.signing_timestamp <= prev:
                continue
            last[info.stream] = info.signing_timestamp
        out.append((f, msg))
    return out


_FIELDS = ("start_ms", "next_trigger_ms", "period_ms", "flags", "event_threshold_cm", "count")


def _compare(index: int, time_ms: int, rec: InputTrajectory, new: InputTrajectory,
             ids: bool = False) -> tuple[Difference | None, int]:
    """(first difference or None, max code difference) of one pair of trajectories
    (``ids``: the trajectory ids too)."""
    for name in ("trajectory_id", *_FIELDS) if ids else _FIELDS:
        a, b = getattr(rec, name), getattr(new, name)
        if a != b:
            return Difference(time_ms, index, name, int(a), int(b)), 0
    worst = 0
    for i, (a, b) in enumerate(zip(rec.codes, new.codes, strict=True)):
        d = abs(a - b)
        if d > CODE_TOLERANCE:
            return Difference(time_ms, index, f"codes[{i}]", a, b), d
        worst = max(worst, d)
    return None, worst


def _summary(t: InputTrajectory) -> str:
    return (f"trajectory id {t.trajectory_id} start_ms {t.start_ms} next_trigger_ms "
            f"{t.next_trigger_ms} count {t.count}")


def _asks(state: VehicleState) -> bool:
    """Whether the controller answers ``state`` with a trajectory (Controller.on_state)."""
    return not (state.reason in (Reason.END, Reason.LOCAL_ENTERED) or state.mode == Mode.LOCAL)


def _wall_per_ms(states: list[tuple[Frame, VehicleState]]) -> float | None:
    """Recorder-clock ns per vehicle ms (the run's time scale), the median over successive
    states; None in lockstep (every lead 0: the vehicle waits for its answers)."""
    if not any(s.lead_ms for _, s in states):
        return None
    slopes = sorted((b.log_time_ns - a.log_time_ns) / (sb.time_ms - sa.time_ms)
                    for (a, sa), (b, sb) in zip(states, states[1:], strict=False)
                    if sb.time_ms > sa.time_ms)
    return slopes[len(slopes) // 2] if slopes else None


def verify_recording(rec: Recording, vehicle: str | None = None) -> VerifyResult:
    """Re-run the controller on ``rec``'s states (only vehicle ``vehicle``'s if given: its
    ``stmpc/<vehicle>/...`` frames); see the module docstring. ValueError (one line) for a
    damaged recording, or one that names no scenario or policy."""
    from stmpc.controller.controller import Controller
    from stmpc.controller.node import plausible, set_lead
    from stmpc.controller.policies import make_policy

    if rec.damage:
        raise ValueError(f"{rec.damage_line()}; not verified")
    if vehicle is not None:
        from dataclasses import replace

        from stmpc.logs.report import vehicle_of

        rec = replace(rec, frames=[f for f in rec.frames if vehicle_of(f.key) == vehicle])
    scenario = _scenario_of(rec)
    policy_name = rec.metadata.get("policy") or ""
    if not policy_name:
        raise ValueError(f"{rec.path}: no policy in the metadata record; cannot verify")
    period = scenario.run.period_ms
    states = _fresh_states(rec)
    answers = [(f, m) for f, m in ((f, f.decode()) for f in rec.frames_on("trajectory"))
               if isinstance(m, InputTrajectory)]
    recorded = [m for _, m in answers]
    notes: list[str] = []
    lead = _lead_ms(rec, [s for _, s in states], recorded, notes)
    # dialect v2: every state names its run and request, and every answer the request it
    # answers; a recording without them is paired by rank
    paired = bool(states) and all(s.request_id for _, s in states) and all(
        t.request_id for t in recorded)
    asked_at: dict[tuple[int, int], int] | None = None
    if paired:
        asked_at = {}
        for f, st in states:
            asked_at.setdefault((st.run_id, st.request_id), f.log_time_ns)
    by_request: dict[tuple[int, int], list[tuple[Frame, InputTrajectory]]] = {}
    for f, t in answers:
        by_request.setdefault((t.run_id, t.request_id), []).append((f, t))
    ids = {(t.run_id, t.trajectory_id) for t in recorded}
    ran = {(s.run_id, s.trajectory_id) for _, s in states}
    result = VerifyResult(True, scenario.name, policy_name, lead, len(states), len(recorded), 0,
                          0, 0, rec.complete, notes=notes, vehicle=vehicle)
    if not rec.complete:
        notes.append("note: the recording was not finished (its recorder was killed)")
    policy = make_policy(policy_name, scenario)

    def fresh() -> Controller:
        return Controller(scenario, policy, lead_ms=lead)

    ctl = fresh()
    run_id = states[0][1].run_id if states else 0
    answered: list[tuple[int, int]] = []  # the controller node's last 8 (run, request)
    coalesced: set[tuple[int, int]] = set()
    next_id = 1  # the id of the controller's next new answer
    refused: Counter[str] = Counter()
    late: list[str] = []
    wall_per_ms = _wall_per_ms(states)
    rank = 0  # without request ids: the next recorded trajectory by rank
    for i, (frame, state) in enumerate(states):
        if state.run_id != run_id:  # the vehicle started a new run: so did the controller
            ctl, run_id, next_id = fresh(), state.run_id, 1
            answered.clear()
        why = plausible(state, scenario)
        if why is not None:  # the controller refuses it (counted), never plans from it
            refused[why] += 1
            continue
        ask = (state.run_id, state.request_id)
        if paired and ask in answered:
            continue  # a copy of a request answered already (the node counts it a repeat)
        if paired:
            got = by_request.get(ask, [])
            if not got and _asks(state) and (run_id, next_id) in ids:
                # no trajectory id was spent on it: the controller never answered it
                if ask not in coalesced:  # (a retry goes out twice: named once)
                    coalesced.add(ask)
                    result.timing.append(_coalesced(states, i, by_request))
                continue
        want = state.lead_ms or lead  # each state's lead; the recorded or inferred one else
        if want != ctl.lead_ms:
            set_lead(ctl, want, period)
        new = ctl.on_state(state)
        answered.append(ask)
        del answered[:-8]
        if new is None:
            if paired and got and result.difference is None:
                result.difference = Difference(state.time_ms, result.trajectories_recomputed,
                                               "trajectory", _summary(got[0][1]), None)
            continue
        index = result.trajectories_recomputed
        result.trajectories_recomputed += 1
        fresh_answer = new.trajectory_id == next_id
        if fresh_answer:
            next_id = next_id % 65535 + 1
        if result.difference is not None:
            continue  # keep counting, report the first difference only
        if not paired:
            got = recorded[rank:rank + 1]
            got = [(answers[rank][0], got[0])] if got else []
            rank += 1
        if not got:
            if not rec.complete and not _answered_after(answers, frame, asked_at):
                result.trajectories_recomputed -= 1
                notes.append(f"note: the recording ends before trajectory #{index} "
                             f"(t = {state.time_ms / 1000:g} s); the states after it are not "
                             "verified")
                break
            if paired and fresh_answer and (run_id, new.trajectory_id) not in ran and (
                    _answered_after(answers, frame, asked_at)):
                # its id is spent and no state says the vehicle ran it: lost on the link
                result.timing.append(Timing(
                    state.time_ms, state.request_id, "answer",
                    f"trajectory id {new.trajectory_id} (the answer to request "
                    f"{state.request_id}, {state.reason.name}) is not in the recording and no "
                    "later state says the vehicle ran it: lost on the link (the controller "
                    "answered: its later answers carry the next ids)"))
                continue
            result.difference = Difference(state.time_ms, index, "trajectory", None,
                                           _summary(new))
            continue
        for f, old in got:  # a retry's answer goes out twice: each copy as recomputed
            diff, worst = _compare(index, state.time_ms, old, new, ids=paired)
            result.compared += 1
            result.max_code_diff = max(result.max_code_diff, worst)
            if diff is not None:
                result.difference = diff
                break
        if wall_per_ms is not None:
            due_ns = frame.log_time_ns + (new.start_ms - state.time_ms) * wall_per_ms
            if got[0][0].log_time_ns > due_ns:
                late.append(f"request {state.request_id} (t = {state.time_ms / 1000:g} s, "
                            f"+{(got[0][0].log_time_ns - due_ns) / 1e6:.0f} ms)")
    if result.difference is None and paired:
        heard = {(st.run_id, st.request_id) for _, st in states}
        unasked = [(f, t) for f, t in answers if (t.run_id, t.request_id) not in heard]
        end_ns = max((f.log_time_ns for f, _ in states), default=0)
        if not rec.complete and unasked and all(f.log_time_ns >= end_ns for f, _ in unasked):
            # the recorder heard these answers before their states, and was killed between
            notes.append(f"note: the recording ends before the state{'s'[:len(unasked) - 1]} "
                         "that asked for trajectory id "
                         f"{', '.join(str(t.trajectory_id) for _, t in unasked)}; not verified")
            unasked = []
        extra = unasked[0][1] if unasked else None
        if extra is not None:
            result.difference = Difference(extra.start_ms, result.trajectories_recomputed,
                                           "trajectory", _summary(extra), None)
    elif result.difference is None and len(recorded) > rank:
        extra = recorded[rank]
        result.difference = Difference(extra.start_ms, result.trajectories_recomputed,
                                       "trajectory", _summary(extra), None)
    if refused:
        notes.append(f"note: states the controller refuses (never planned from): "
                     f"{dict(refused)}")
    leads = sorted({st.lead_ms for _, st in states if st.lead_ms})
    if leads:
        result.lead_ms = ctl.lead_ms  # the last one planned over
        notes.append(f"note: lead_ms from each state (dialect v2): {leads}")
    if late:
        notes.append(f"note: late (answer heard after its plan's start, by the recorder's "
                     f"clock at {wall_per_ms / 1e6:.3g} wall ms per vehicle ms): "
                     f"{', '.join(late)}")
    result.ok = result.difference is None and result.compared > 0
    return result


def _answered_after(answers: list[tuple[Frame, InputTrajectory]], frame: Frame,
                    asked_at: dict[tuple[int, int], int] | None = None) -> bool:
    """Whether the recording went on past the answer to the state in ``frame``: an answer was
    recorded after it, to a request whose state was recorded after it too (``asked_at``:
    request -> when its state was first recorded; None: any answer). An answer to an earlier
    request can be logged after a later state: the recorder hears the two on two paths."""
    t0 = frame.log_time_ns
    return any(f.log_time_ns > t0 and (asked_at is None or asked_at.get(
        (t.run_id, t.request_id), t0) > t0) for f, t in answers)


def _coalesced(states: list[tuple[Frame, VehicleState]], i: int,
               by_request: dict[tuple[int, int], list[tuple[Frame, InputTrajectory]]]
               ) -> Timing:
    """The named decision for state ``i``, which the controller never answered."""
    frame, state = states[i]
    later = next(((f, s) for f, s in states[i + 1:]
                  if by_request.get((s.run_id, s.request_id))), None)
    instead = ""
    if later is not None:
        instead = (f"; the controller answered request {later[1].request_id} (t = "
                   f"{later[1].time_ms / 1000:g} s), heard "
                   f"{(later[0].log_time_ns - frame.log_time_ns) / 1e6:.0f} ms later")
    return Timing(state.time_ms, state.request_id, "answered request",
                  f"request {state.request_id} ({state.reason.name}, lead {state.lead_ms} ms) "
                  f"got no answer and no trajectory id was spent on it{instead}: the "
                  "controller answers only the newest of the states that come while it is "
                  "busy (coalesced), and the recording holds when each came by the "
                  "recorder's clock only")


def _lead_ms(rec: Recording, states: list[VehicleState], trajectories: list[InputTrajectory],
             notes: list[str]) -> int:
    """The controller's delay compensation (real time): from the metadata, else inferred.

    With a lead, the vehicle sends its state ``lead_ms`` before t_{n+1} and the plan starts at
    t_{n+1}; so the most common gap between a trajectory's start and the last state before it
    is the lead (0 in lockstep).
    """
    if rec.metadata.get("lead_ms"):
        return int(rec.metadata["lead_ms"])
    times = sorted(s.time_ms for s in states)
    gaps: Counter[int] = Counter()
    for t in trajectories:
        i = bisect.bisect_right(times, t.start_ms)
        if i:
            gaps[t.start_ms - times[i - 1]] += 1
    lead = gaps.most_common(1)[0][0] if gaps else 0
    if lead:
        notes.append(f"note: lead_ms = {lead}, inferred from the recorded trigger times")
    return lead
