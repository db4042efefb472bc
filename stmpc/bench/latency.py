"""`stmpc bench latency`: state published -> trajectory in the vehicle's buffer, over Zenoh on
loopback, with the controller's solve time reported apart.

The controller is a real process (`stmpc controller --stay`); this process plays the vehicle:
it publishes signed states taken from a periodic run of the scenario, one at a time, and
times each until the answer is decoded and loaded into a TrajectoryBuffer.
"""

from __future__ import annotations

import queue
import signal
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bus.transport import VEHICLE_SYSID, Keys, TransportOptions, zenoh_config
from model.scenario import Scenario
from protocol import (
    Codec,
    ContentLimits,
    InputTrajectory,
    Mode,
    Reason,
    VehicleState,
    dequantize,
    derive_key,
    generate_key,
    load_key,
)
from stmpc.demo import free_port, spawn_node
from stmpc.simulate import run_inprocess
from vehicle_sim.buffer import TrajectoryBuffer

__all__ = ["run_latency_bench"]


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q))


def run_latency_bench(scenario: Scenario, count: int = 200, policy: str = "periodic",
                      timeout_s: float = 10.0) -> dict[str, Any]:
    import zenoh

    work = Path(tempfile.mkdtemp(prefix="stmpc-latency-"))
    key_path = work / "key"
    generate_key(str(key_path))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("bench")
    states = run_inprocess(scenario, "periodic", 0).history.states[:-1]
    period = scenario.run.period_ms
    # the controller signs with the vehicle's own key, derived from the fleet key (#13)
    codec = Codec(system_id=VEHICLE_SYSID, key=derive_key(load_key(str(key_path)),
                                                          keys.vehicle_id), clock=time.time,
                  limits=ContentLimits.from_limits(scenario.limits, scenario.ocp.horizon_samples))
    answers: queue.Queue[tuple[float, bytes]] = queue.Queue()
    up: queue.Queue[bool] = queue.Queue()
    buffer = TrajectoryBuffer(period)
    rtt_ms: list[float] = []
    with zenoh.open(zenoh_config(TransportOptions(listen=(endpoint,)))) as session:
        pub = session.declare_publisher(
            keys.state, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        session.declare_subscriber(keys.trajectory,
                                   lambda s: answers.put((time.perf_counter(),
                                                          s.payload.to_bytes())))
        session.liveliness().declare_subscriber(
            keys.controller_alive, lambda s: up.put(s.kind == zenoh.SampleKind.PUT),
            history=True)
        token = session.liveliness().declare_token(keys.vehicle_alive)
        ctrl = spawn_node("controller", [
            "controller", "--scenario", scenario.name, "--key", str(key_path), "--connect",
            endpoint, "--policy", policy, "--stay", "--vehicle-id", keys.vehicle_id], work)
        try:
            if not up.get(timeout=60):
                raise RuntimeError("controller did not come up")
            for i in range(count):
                x = states[i % len(states)]
                msg = VehicleState(time_ms=i * period, x_m=float(x[0]), y_m=float(x[1]),
                                   heading_rad=float(x[2]), mode=Mode.MPC,
                                   reason=Reason.TRIGGER, trajectory_id=i)
                frame = codec.encode(msg)
                t0 = time.perf_counter()
                pub.put(frame)
                t1, data = answers.get(timeout=timeout_s)
                traj = codec.decode(data)
                assert isinstance(traj, InputTrajectory)
                buffer.load(traj.start_ms, dequantize(traj.codes, scenario.limits.box))
                rtt_ms.append((time.perf_counter() - t0) * 1e3)
        finally:
            ctrl.proc.send_signal(signal.SIGINT)
            out, _ = ctrl.proc.communicate(timeout=30)
            token.undeclare()
    import json

    report = json.loads(out.strip().splitlines()[-1])
    solve = report["solve_ms"]
    p50 = statistics.median(rtt_ms)
    solve_p50 = statistics.median(solve)
    overhead = [r - s for r, s in zip(rtt_ms, solve, strict=False)]
    return {
        "p50_ms": round(p50, 3),
        "p99_ms": round(_percentile(rtt_ms, 99), 3),
        "solve_p50_ms": round(solve_p50, 3),
        "overhead_p50_ms": round(statistics.median(overhead), 3),
        "count": count,
    }
