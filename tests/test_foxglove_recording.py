"""A demo recording is what Foxglove opens and draws.

* The mirror schemas are in the JSON-schema subset Foxglove's parser takes (one string `type`,
  no null, `required`, `additionalProperties: false`, integer bounds), and every mirror message
  validates against its schema (jsonschema, a real validator).
* The well-known channels carry the Foxglove SDK's own schema records, and `@mcap/core` (npm,
  run with node) reads them back: schema names, counts, and poses equal to the recorded states.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import jsonschema
import pytest
from mcap.reader import make_reader

from stmpc.logs.channels import MIRROR_SCHEMAS
from stmpc.logs.reader import read_recording
from stmpc.protocol import InputTrajectory, VehicleState
from stmpc.demo import DemoConfig, run_demo
from tests.thirdparty import run_node

TYPES = {"object", "array", "string", "number", "integer", "boolean"}
WELL_KNOWN = {
    "/auv1/pose": "foxglove.PoseInFrame",
    "/auv1/plan": "foxglove.PosesInFrame",
    "/auv1/scene": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
    "/log": "foxglove.Log",
}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("fox")
    summary = run_demo(DemoConfig(out_dir=str(out)))
    return summary, Path(summary["mcap"])


def subset_errors(node: Any, path: str = "$") -> list[str]:
    """Where a schema leaves the subset of JSON Schema that Foxglove documents and parses.

    The rules are those of the parser Foxglove and Lichtblick run on a `jsonschema` channel
    (packages/mcap-support/src/parseJsonSchema.ts, read, not copied): every object has
    `properties`; each field's `type` is one of boolean, string, number, integer, object,
    array (a list of types, or "null", throws and drops the topic); array items are one of
    those but not an array; a string's only `contentEncoding` is base64. Stricter here: no
    oneOf/anyOf/allOf/$ref at all, `required` and `additionalProperties: false` on every
    object, bounds on every integer."""
    errors: list[str] = []
    if not isinstance(node, dict):
        return [f"{path}: not an object"]
    t = node.get("type")
    if not isinstance(t, str) or t not in TYPES:
        errors.append(f"{path}: type {t!r} is not one string of {sorted(TYPES)}")
    if "null" in json.dumps(node.get("type")) or node.get("default", 0) is None:
        errors.append(f"{path}: null")
    for k in ("anyOf", "oneOf", "allOf", "$ref", "patternProperties"):
        if k in node:
            errors.append(f"{path}: {k}")
    if t == "object":
        props = node.get("properties")
        if not isinstance(props, dict) or not props:
            errors.append(f"{path}: object without properties")
            props = {}
        req = node.get("required")
        if not isinstance(req, list) or not req or not set(req) <= set(props):
            errors.append(f"{path}: required {req!r} is not a non-empty subset of properties")
        if node.get("additionalProperties") is not False:
            errors.append(f"{path}: additionalProperties is not false")
        for name, sub in props.items():
            errors += subset_errors(sub, f"{path}.{name}")
    elif t == "array":
        items = node.get("items")
        if isinstance(items, dict) and items.get("type") == "array":
            errors.append(f"{path}: an array of arrays")
        errors += subset_errors(items, f"{path}[]")
    elif t == "string" and node.get("contentEncoding", "base64") != "base64":
        errors.append(f"{path}: contentEncoding {node['contentEncoding']!r}")
    elif t == "integer" and not ("minimum" in node and "maximum" in node):
        errors.append(f"{path}: integer without bounds")
    return errors


def test_the_subset_check_can_fail() -> None:
    """The schema the issue found Foxglove rejecting is flagged, and so is a permissive one."""
    old = {"type": "object", "properties": {"signing_timestamp": {"type": ["integer", "null"]},
                                            "grid": {"type": "array", "items": {
                                                "type": "array", "items": {"type": "number"}}}}}
    errors = subset_errors(old)
    assert any("signing_timestamp: type" in e for e in errors)
    assert any("grid: an array of arrays" in e for e in errors)
    assert any("additionalProperties" in e for e in errors)
    assert any("required" in e for e in errors)


def test_every_schema_in_a_demo_recording_is_in_the_subset(demo: tuple[dict, Path]) -> None:
    _, path = demo
    checked = 0
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        validators = {}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            if schema.encoding != "jsonschema":
                continue
            doc = json.loads(schema.data)
            assert subset_errors(doc) == [], schema.name
            jsonschema.Draft202012Validator.check_schema(doc)
            validators[channel.id] = jsonschema.Draft202012Validator(doc)
            checked += 1
        assert checked == 3  # state, trajectory, status
        messages = 0
        for _, channel, message in reader.iter_messages():
            if channel.id in validators:
                validators[channel.id].validate(json.loads(message.data))
                messages += 1
    assert messages > 0
    # every schema the package defines is in the subset, not only those this run used
    for name, data in MIRROR_SCHEMAS.values():
        assert subset_errors(json.loads(data)) == [], name


def test_the_well_known_channels_are_the_sdks_own(demo: tuple[dict, Path]) -> None:
    _, path = demo
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    seen = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        if channel.message_encoding != "protobuf":
            continue
        sdk = getattr(fm, schema.name.removeprefix("foxglove.")).get_schema()
        assert (schema.name, schema.encoding, schema.data) == (sdk.name, sdk.encoding, sdk.data)
        seen[channel.topic] = schema.name
    assert seen == WELL_KNOWN


def _heading(q: dict[str, float]) -> float:
    assert abs(q["x"]) < 1e-12 and abs(q["y"]) < 1e-12  # a pure yaw
    return 2 * math.atan2(q["z"], q["w"])


def test_mcap_core_reads_poses_equal_to_the_recorded_states(demo: tuple[dict, Path]) -> None:
    summary, path = demo
    out = run_node("read_mcap.mjs", str(path))
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    by_topic = {c["topic"]: c for c in got["channels"]}
    for topic, name in WELL_KNOWN.items():
        assert by_topic[topic]["schemaName"] == name
        assert by_topic[topic]["messageEncoding"] == "protobuf"
    rec = read_recording(path)
    assert got["statisticsMessageCount"] == rec.statistics.message_count
    states = [m for m in (f.decode() for f in rec.frames_on("state"))
              if isinstance(m, VehicleState)]
    poses = [m["msg"] for m in got["messages"] if m["topic"] == "/auv1/pose"]
    assert len(poses) == len(states) > 3
    for pose, s in zip(poses, states, strict=True):
        assert pose["frame_id"] == "world"
        assert (pose["pose"]["position"]["x"], pose["pose"]["position"]["y"]) == (s.x_m, s.y_m)
        assert math.isclose(_heading(pose["pose"]["orientation"]), s.heading_rad, abs_tol=1e-9)
    # transform world -> auv1 at each state, plus the fixed enu -> world
    tfs = [m["msg"] for m in got["messages"] if m["topic"] == "/tf"]
    assert [t["child_frame_id"] for t in tfs].count("auv1") == len(states)
    assert tfs[0]["parent_frame_id"] == "enu" and tfs[0]["child_frame_id"] == "world"
    # one plan per solve, each starting at the state it answers (no lead in lockstep)
    solves = {(t.trajectory_id, t.start_ms) for t in (f.decode() for f in rec.frames_on("trajectory"))
              if isinstance(t, InputTrajectory) and t.count}
    plans = [m["msg"] for m in got["messages"] if m["topic"] == "/auv1/plan"]
    assert len(plans) == len(solves) == summary["solves"]
    by_time = {s.time_ms: s for s in states}
    for plan, start in zip(plans, sorted(t for _, t in solves), strict=True):
        first = plan["poses"][0]["position"]
        assert (first["x"], first["y"]) == (by_time[start].x_m, by_time[start].y_m)
    # a log line per mode change the vehicle made, after the line for the first state
    logs = [m["msg"]["message"] for m in got["messages"] if m["topic"] == "/log"]
    changes = [tuple(line.split("mode ")[1].split(" (")[0].split(" -> ")) for line in logs[1:]]
    assert changes == [(a, b) for _, a, b, _ in summary["vehicle"]["transitions"]]
    # the scene: the vehicle, xi_f, the target, one marker per trigger
    ids = {e["id"] for m in got["messages"] if m["topic"] == "/auv1/scene"
           for e in m["msg"]["entities"]}
    assert {"auv1/vehicle", "auv1/xi_f", "auv1/target"} <= ids
    assert len([i for i in ids if i.startswith("auv1/trigger/")]) == summary["solves"]


# -- the layout -------------------------------------------------------------------------------

def test_the_layout_file_is_generated(tmp_path: Path) -> None:
    from stmpc.logs.layout import foxglove_layout

    doc = Path(__file__).resolve().parents[1] / "docs" / "foxglove_layout.json"
    assert json.loads(doc.read_text()) == foxglove_layout(), "run: python -m stmpc.logs.layout --write docs/foxglove_layout.json"


def test_every_topic_and_field_the_layout_names_is_in_a_demo_recording(
        demo: tuple[dict, Path]) -> None:
    from stmpc.logs.layout import foxglove_layout, layout_paths

    layout = foxglove_layout()
    _, path = demo
    with path.open("rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        first = {}
        for _, channel, message in reader.iter_messages():
            if channel.message_encoding == "json" and channel.topic not in first:
                first[channel.topic] = json.loads(message.data)
    assert set(layout["configById"]["3D!view"]["topics"]) <= topics
    assert layout["configById"]["RosOut!log"]["topicToRender"] in topics
    paths = layout_paths(layout)
    assert len(paths) == 8
    for p in paths:
        assert p.startswith('"')
        topic, field = p[1:].split('".')
        assert topic in topics, p
        assert isinstance(first[topic][field], (int, float)), p
    # the panels the mosaic names are the ones configured
    names: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, str):
            names.append(node)
        else:
            walk(node["first"])
            walk(node["second"])

    walk(layout["layout"])
    assert sorted(names) == sorted(layout["configById"])


def test_a_plan_with_a_lead_starts_from_the_state_advanced_by_the_plan_in_force() -> None:
    """Delay compensation: the answer to a state sent lead_ms before t_{n+1} starts at t_{n+1};
    the view rolls it out from that state advanced over the lead with the previous plan's
    input, as the controller predicted it."""
    import numpy as np

    from stmpc.logs.foxglove import FoxgloveView
    from stmpc.model.kinematics import step_exact
    from stmpc.model.scenario import load_scenario
    from stmpc.protocol import Codec, Mode, Reason, TrajectoryFlags, dequantize
    from stmpc.protocol.packing import quantize

    s = load_scenario("seed")
    box = s.limits.box
    enc = Codec(system_id=1, key=None, clock=lambda: 1.7e9, require_signed=False)

    def plan(tid: int, start: int, request: int, u: list[list[float]]) -> bytes:
        return enc.encode(InputTrajectory(
            trajectory_id=tid, start_ms=start, period_ms=1000, next_trigger_ms=start + 3000,
            flags=TrajectoryFlags.DUAL_MODE, event_threshold_cm=0,
            codes=quantize(u, box, s.limits.input_norm_max), run_id=7, request_id=request))

    def state(t: int, x: float, y: float, h: float, request: int, lead: int) -> bytes:
        return enc.encode(VehicleState(time_ms=t, x_m=x, y_m=y, heading_rad=h, mode=Mode.MPC,
                                       reason=Reason.TRIGGER, trajectory_id=1, run_id=7,
                                       request_id=request, lead_ms=lead))

    view = FoxgloveView(s)
    u1 = [[1.0, 0.2, 0.1], [1.2, 0.0, -0.1], [0.8, -0.3, 0.2]]
    feed = [("state", state(0, -40.0, 10.0, 0.3, 1, 0)), ("trajectory", plan(1, 0, 1, u1)),
            ("state", state(2800, -37.5, 10.5, 0.35, 2, 200)),
            ("trajectory", plan(2, 3000, 2, [[0.5, 0.0, 0.0]] * 3))]
    plans = []
    for kind, frame in feed:
        for vm in view.feed(f"stmpc/auv1/{kind}", frame, 10**18):
            if vm.topic == "/auv1/plan":
                plans.append(vm)
    assert len(plans) == 2
    from foxglove.messages import PosesInFrame

    assert plans[1].schema[0] == PosesInFrame.get_schema().name
    x2 = step_exact(np.array([-37.5, 10.5, np.float32(0.35)]),
                    dequantize(quantize(u1, box, s.limits.input_norm_max), box)[2], 0.2)
    first = view.rollouts("auv1")[1][0]
    np.testing.assert_allclose(first, x2, atol=1e-12)
    assert not np.allclose(first[:2], [-37.5, 10.5])  # it did move over the lead


def test_a_plan_heard_before_its_state_is_drawn_from_that_state(demo: tuple[dict, Path]) -> None:
    """The recorder hears a state and its answer on two paths; under load it logged an answer
    first (a loaded CI run), and the plan was drawn from the state before: 0.15 m off."""
    from stmpc.logs.foxglove import FoxgloveView
    from stmpc.model.scenario import load_scenario

    _, path = demo
    rec = read_recording(path)
    frames = [f for f in rec.frames if f.key.endswith(("/state", "/trajectory"))]
    ask = lambda m: (m.run_id, m.request_id)  # noqa: E731
    swapped = list(frames)
    moved = 0
    for i in range(len(swapped) - 1, 0, -1):  # every answer just before its own state
        a, b = swapped[i - 1], swapped[i]
        if a.key.endswith("/state") and b.key.endswith("/trajectory") and \
                ask(a.decode()) == ask(b.decode()):
            swapped[i - 1], swapped[i] = b, a
            moved += 1
        elif a.key.endswith("/trajectory") and b.key.endswith("/state") and \
                ask(a.decode()) == ask(b.decode()):
            moved += 1  # the recorder already logged this answer first (under load)
    assert moved >= 3  # answers just before their own states, in what the view is fed
    by_request = {ask(m): m for m in (f.decode() for f in frames) if isinstance(m, VehicleState)}
    drawn = {}
    for order in ("recorded", "swapped"):
        view = FoxgloveView(load_scenario("seed"))
        for f in frames if order == "recorded" else swapped:
            view.feed(f.key, f.data, f.log_time_ns)
        drawn[order] = [r.tolist() for r in view.rollouts("auv1")]
    assert drawn["swapped"] == drawn["recorded"] and len(drawn["recorded"]) >= 3
    plans = [m for m in (f.decode() for f in frames)
             if isinstance(m, InputTrajectory) and m.count]
    for xs, t in zip(drawn["swapped"], plans, strict=True):
        s = by_request[ask(t)]
        assert (xs[0][0], xs[0][1]) == (s.x_m, s.y_m)
