"""a state that finds the controller idle is answered in Zenoh's callback thread.

The rules of controller.node.InlineGate (who handles a frame), then the controller node over a
real Zenoh session on loopback: the same answers with and without inline answering.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from stmpc.bus.identity import vehicle_sysid
from stmpc.bus.transport import Keys, TransportOptions, zenoh_config
from stmpc.controller.controller import Controller
from stmpc.controller.node import ControllerOptions, InlineGate, run_controller
from stmpc.controller.policies import make_policy
from stmpc.protocol import (
    Codec,
    ContentLimits,
    InputTrajectory,
    Mode,
    Reason,
    VehicleState,
    derive_key,
    generate_key,
    load_key,
)
from stmpc.demo import free_port
from stmpc.simulate import run_inprocess


def _drain(inbox: queue.Queue) -> list:
    items = []
    while not inbox.empty():
        items.append(inbox.get_nowait())
    return items


def test_an_idle_gate_answers_inline_once_then_queues_until_the_main_thread_drains() -> None:
    inbox: queue.Queue = queue.Queue()
    gate = InlineGate(inbox)
    assert gate.take_inline(("frame", b"1"))  # idle: handled in the callback
    assert not gate.take_inline(("frame", b"2"))  # busy: queued, never concurrent
    gate.inline_done()
    # re-armed only by the main thread: a state delivered right after an inline answer (it
    # waited in Zenoh during the solve) is queued, where newer ones can coalesce with it
    assert not gate.take_inline(("frame", b"3"))
    items = [inbox.get_nowait()]
    gate.begin_batch(items)
    assert items == [("frame", b"2"), ("rearm", None), ("frame", b"3")]
    gate.end_batch(len(items))
    assert gate.queued == 0 and gate.armed
    assert gate.take_inline(("frame", b"4"))
    gate.inline_done()


def test_a_state_never_overtakes_a_queued_item() -> None:
    inbox: queue.Queue = queue.Queue()
    gate = InlineGate(inbox)
    gate.put(("status", b"s"))
    assert not gate.take_inline(("frame", b"1"))  # behind the status, in order
    items = [inbox.get_nowait()]  # the main thread took one item and has not handled it
    assert not gate.take_inline(("frame", b"2"))
    gate.begin_batch(items)
    gate.end_batch(len(items))
    assert [k for k, _ in items] == ["status", "frame", "frame"] and gate.armed


def test_the_main_thread_waits_for_an_inline_answer_and_close_stops_them() -> None:
    inbox: queue.Queue = queue.Queue()
    gate = InlineGate(inbox)
    assert gate.take_inline(("frame", b"1"))
    gate.put(("status", b"s"))
    done = threading.Event()
    seen: list[bool] = []

    def main_thread() -> None:
        items = [inbox.get(timeout=10)]
        gate.begin_batch(items)  # must wait for the inline answer to finish
        seen.append(done.is_set())
        gate.end_batch(len(items))

    t = threading.Thread(target=main_thread)
    t.start()
    done.set()
    gate.inline_done()
    t.join(timeout=10)
    assert seen == [True]
    gate.close()
    gate.close()  # idempotent: the node closes it after its loop and again on the way out
    assert not gate.take_inline(("frame", b"2"))  # closed: queued, never handled inline
    assert not InlineGate(queue.Queue(), inline=False).take_inline(("frame", b"x"))


def _states(scenario, count: int) -> list[VehicleState]:
    xs = run_inprocess(scenario, "periodic", 0).history.states[:count]
    period = scenario.run.period_ms
    return [VehicleState(time_ms=k * period, x_m=float(x[0]), y_m=float(x[1]),
                         heading_rad=float(x[2]), mode=Mode.MPC,
                         reason=Reason.START if k == 0 else Reason.TRIGGER, trajectory_id=k,
                         run_id=7, request_id=k + 1) for k, x in enumerate(xs)]


@pytest.mark.parametrize("inline", [True, False])
def test_controller_node_answers_the_same_inline_or_not(seed_scenario, tmp_path: Path,
                                                         inline: bool) -> None:
    import zenoh

    keys = Keys("inline-test")
    key_path = tmp_path / "key"
    generate_key(str(key_path))
    fleet = load_key(str(key_path))
    key = derive_key(fleet, keys.vehicle_id, "uplink")  # the test plays the vehicle
    limits = ContentLimits.from_limits(seed_scenario.limits,
                                       seed_scenario.ocp.horizon_samples)
    vehicle = Codec(system_id=vehicle_sysid(keys.vehicle_id), key=key, clock=time.time,
                    limits=limits, verify_key=derive_key(fleet, keys.vehicle_id, "downlink"))
    states = _states(seed_scenario, 12)
    # what the controller must answer: the same Controller, in process
    ref = Controller(seed_scenario, make_policy("periodic", seed_scenario, None))
    expected = []
    for st in states:
        out = ref.on_state(st)
        expected.append(replace(out, target_system=vehicle_sysid(keys.vehicle_id), run_id=7,
                                request_id=st.request_id))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    opts = ControllerOptions(policy="periodic", key_path=str(key_path), log_triggers=False,
                             inline_answers=inline)
    result: list = []
    answers: queue.Queue = queue.Queue()
    with zenoh.open(zenoh_config(TransportOptions(listen=(endpoint,)))) as session:
        pub = session.declare_publisher(keys.state, express=True)
        session.declare_subscriber(keys.trajectory,
                                   lambda s: answers.put(s.payload.to_bytes()))
        up: queue.Queue = queue.Queue()
        session.liveliness().declare_subscriber(
            keys.controller_alive, lambda s: up.put(s.kind == zenoh.SampleKind.PUT),
            history=True)
        node = threading.Thread(target=lambda: result.append(run_controller(
            seed_scenario, TransportOptions(connect=(endpoint,)), keys, opts, stop, ready)))
        node.start()
        try:
            assert ready.wait(60) and up.get(timeout=60)
            got = []
            for st in states:  # one at a time, as the latency bench and a vehicle do
                pub.put(vehicle.encode(st))
                got.append(vehicle.decode(answers.get(timeout=30)))
        finally:
            stop.set()
            node.join(timeout=60)
    report = result[0]
    assert all(isinstance(g, InputTrajectory) for g in got)
    assert got == expected  # the same plans, ids, times and flags, bit for bit
    assert report.trajectories_sent == len(states) and report.coalesced == 0
    assert report.wakeups == len(states)  # one per state: the stop wakes nothing
    if inline:
        assert 1 <= report.inline_answers <= len(states)
    else:
        assert report.inline_answers == 0
