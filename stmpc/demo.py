"""`stmpc demo`: the vehicle, the controller and the recorder as three real processes over
Zenoh on loopback, the seed scenario in simulated time, and a summary of what was saved.

Rule: a child that fails makes the demo fail with that child's exit status, its stderr shown;
Ctrl-C (or SIGTERM) stops all of them, and no process is left behind. Every argument is checked
before any process starts (exit 2, one line). A run in which the vehicle does not end in xi_f
exits 1. The signing key the demo makes lives in a temporary directory that is removed on every
exit path (done, failed, interrupted).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Concatenate, ParamSpec, TypeVar

from stmpc.bus.args import (
    PARENT_PID_ENV,
    CliError,
    nonneg_float,
    output_dir,
    port,
    positive_float,
    probability,
)
from stmpc.bus.cli import fleet_key_file, link_preset, node_seed, scenario_name
from stmpc.controller.cli import policy_name
from stmpc.bridges.cli import mavlink_endpoint, server_port

__all__ = ["DemoFailed", "add_demo_parser", "free_port", "in_private_work_dir",
           "private_work_dir", "run_demo", "spawn_node"]

P = ParamSpec("P")
R = TypeVar("R")


class DemoFailed(RuntimeError):
    def __init__(self, name: str, code: int, stderr: str) -> None:
        super().__init__(f"{name} exited with status {code}\n--- {name} stderr ---\n{stderr}")
        self.name = name
        self.code = code


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    stderr_path: Path
    stdout: str = ""

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text()[-4000:]
        except OSError:
            return ""


def spawn_node(name: str, args: list[str], workdir: Path,
               registry: list[Child] | None = None) -> Child:
    """Start ``python -m stmpc.cli ARGS`` with stderr to a file (read on failure).

    Rule: with a registry, the child is in it before a Ctrl-C can interrupt us (signals are
    blocked from fork to append), so stopping the registry never leaves a process behind.
    The child inherits the blocked mask and unblocks it first thing (stmpc.cli.main).
    """
    err = workdir / f"{name}.stderr"
    blocked = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "stmpc.cli", *args],
            stdout=subprocess.PIPE,
            stderr=err.open("w"),
            text=True,
            start_new_session=True,  # our own signal handling; the demo forwards Ctrl-C
            env={**os.environ, PARENT_PID_ENV: str(os.getpid())},  # dies with us (bus.args)
        )
        child = Child(name, proc, err)
        if registry is not None:
            registry.append(child)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    return child


def _stop(children: list[Child], timeout_s: float = 5.0) -> None:
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for c in children:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def last_json(child: Child, timeout_s: float) -> dict[str, Any]:
    """The child's last JSON line on stdout once it exits (killed after ``timeout_s``); {}
    when it printed none (a crashed child: the benches count it, they do not fail)."""
    try:
        out, _ = child.proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.proc.kill()
        out, _ = child.proc.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.strip().startswith("{")]
    try:
        return dict(json.loads(lines[-1])) if lines else {}
    except json.JSONDecodeError:
        return {}


def _finish(child: Child, timeout_s: float, watch: tuple[Child, ...] = ()) -> dict[str, Any]:
    """The child's last stdout line as JSON, once it exits 0. Rule: one of ``watch`` that
    exits non-zero meanwhile fails the demo at once, named (a controller that dies must not
    leave the vehicle waiting for it and then be blamed on the vehicle)."""
    outs: list[str] = []
    reader = threading.Thread(target=lambda: outs.append(child.proc.communicate()[0]),
                              name=f"{child.name}-stdout", daemon=True)
    reader.start()  # drains the pipe, so a long report never blocks the child
    deadline = time.monotonic() + timeout_s
    while reader.is_alive():
        reader.join(0.1)
        for w in watch:
            code = w.proc.poll()
            if code is not None and code != 0:
                raise DemoFailed(w.name, code, w.stderr())
        if reader.is_alive() and time.monotonic() > deadline:
            child.proc.kill()
            reader.join()
            raise DemoFailed(child.name, -9, f"(did not finish within {timeout_s} s)\n"
                             + child.stderr())
    if child.proc.returncode != 0:
        raise DemoFailed(child.name, child.proc.returncode, child.stderr())
    lines = [ln for ln in (outs[0] if outs else "").splitlines() if ln.strip()]
    return json.loads(lines[-1]) if lines else {}


def _await_ready(child: Child, timeout_s: float, watch: tuple[Child, ...] = ()) -> None:
    """Block until the child prints its first stdout line (the recorder's {"ready": true},
    once it is recording), so it misses nothing. A child that exits first, or one of
    ``watch`` that exits meanwhile (its stdout reaches EOF), fails the demo."""
    assert child.proc.stdout is not None
    streams: dict[Any, Child] = {c.proc.stdout: c for c in (child, *watch) if c.proc.stdout}
    readable, _, _ = select.select(list(streams), [], [], timeout_s)
    if child.proc.stdout in readable and child.proc.stdout.readline():
        return
    failed = next((streams[s] for s in readable if s is not child.proc.stdout), child)
    try:
        code = failed.proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        code = -1
    why = "" if readable else f"(not ready within {timeout_s} s)\n"
    raise DemoFailed(failed.name, code, why + failed.stderr())


@dataclass
class DemoConfig:
    scenario: str = "seed"
    policy: str = "structured"
    seed: int = 0
    realtime: bool = False
    time_scale: float = 1.0
    record: bool = True
    out_dir: str = "runs"
    key: str | None = None
    port: int | None = None
    link: str | None = None
    loss: float = 0.0
    extra_vehicle: list[str] = field(default_factory=list)
    extra_controller: list[str] = field(default_factory=list)
    timeout_s: float = 300.0
    # bridges: argument lists of `stmpc foxglove` / `stmpc gcs`, started before the
    # controller and followed like the recorder (--until-vehicle-leaves)
    bridges: list[list[str]] = field(default_factory=list)
    # mutual TLS with certificates made for this run, an ACL on every role
    secure: bool = False
    # with a `foxglove --wait-client` bridge: how long the mission waits for a client (None:
    # until one subscribes); after that it starts without one
    foxglove_wait_s: float | None = None
    # the vehicle commands the stand-in ArduSub over MAVLink (stmpc/autopilot_demo.py), with
    # these extra autopilot-sim flags
    autopilot_sim: bool = False
    extra_autopilot: list[str] = field(default_factory=list)


def link_in_force(scenario: str, link: str | None, loss: float) -> Any:
    """The model.link profile the run uses: the flags over the scenario's ``[link]``."""
    from stmpc.model.link import parse_link
    from stmpc.model.scenario import load_scenario

    s = load_scenario(scenario)
    return parse_link(link or s.link.preset, loss or s.link.loss)


def _lead(cfg: DemoConfig) -> int:
    """Real time: ask early enough that the answer arrives over the link in time."""
    from stmpc.bus.cli import check_lead
    from stmpc.model.scenario import load_scenario

    s = load_scenario(cfg.scenario)
    profile = link_in_force(cfg.scenario, cfg.link, cfg.loss)
    lead = profile.lead_ms(s.run.period_ms // s.disturbance.substeps, s.run.period_ms)
    if cfg.realtime:  # the vehicle would refuse it: say so before anything starts
        check_lead(lead, s, f"--link {profile.name}: its round trip "
                            f"({profile.round_trip_s():.1f} s) needs a lead of {lead} ms")
    return lead


@contextmanager
def private_work_dir(prefix: str) -> Iterator[Path]:
    """A new directory only we can enter (``tempfile.mkdtemp``: mode 0700, under TMPDIR) for
    a run's signing key and its children's stderr, removed on every way out: done, an
    exception, Ctrl-C, and SIGTERM, which takes the Ctrl-C path meanwhile (as in
    :func:`run_guarded`; the previous handler is put back after).

    Rule: no secret left on disk. What the user named (``--key PATH``, the recording in
    ``--out``) lives elsewhere and stays. Signals are held while the directory is removed, so a
    second Ctrl-C cannot cut the removal short.
    """
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    if main:
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        work = Path(tempfile.mkdtemp(prefix=prefix))
        try:
            yield work
        finally:
            held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                shutil.rmtree(work, ignore_errors=True)
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, held)
    finally:
        if main:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def in_private_work_dir(prefix: str) -> Callable[[Callable[Concatenate[Path, P], R]],
                                                 Callable[P, R]]:
    """Decorator: the function runs in a :func:`private_work_dir`, given as its first
    argument (callers do not pass it)."""
    def wrap(run: Callable[Concatenate[Path, P], R]) -> Callable[P, R]:
        @functools.wraps(run)
        def wrapped(*args: P.args, **kwargs: P.kwargs) -> R:
            with private_work_dir(prefix) as work:
                return run(work, *args, **kwargs)
        return wrapped
    return wrap


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run the three processes; the summary. The temporary directory (the key the demo made,
    the children's stderr) is removed on every way out, an exception or Ctrl-C included."""
    lead = _lead(cfg)  # a link no controller can plan over is refused before anything is made
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with private_work_dir("stmpc-demo-") as work:
        return _run_demo(cfg, out_dir, work, lead)


def _run_demo(cfg: DemoConfig, out_dir: Path, work: Path, lead: int) -> dict[str, Any]:
    from stmpc.protocol import generate_key

    from stmpc.protocol import load_key
    from stmpc.protocol.attest import write_verify_key

    key = Path(cfg.key) if cfg.key else work / "signing.key"
    if not key.exists():
        generate_key(str(key))
    # the recorder's and the bridges': public, it verifies attestations and signs nothing
    verify_key = write_verify_key(work / "verify.key", load_key(key))
    endpoint = f"tcp/127.0.0.1:{cfg.port or free_port()}"
    zconf: dict[str, list[str]] = {}
    if cfg.secure:  # bus.tls: a CA and a certificate per role, in the directory removed after
        from stmpc.bus.tls import write_secure_deployment

        endpoint = "tls" + endpoint[3:]
        deploy = write_secure_deployment(work / "tls", endpoint,
                                         extra_identities=[b[0] for b in cfg.bridges])
        zconf = {role: ["--zenoh-config", str(path)] for role, path in deploy.items()}
    common = ["--scenario", cfg.scenario, "--key", str(key)]
    link = ["--link", cfg.link] if cfg.link else []
    link += ["--loss", str(cfg.loss)] if cfg.loss else []
    mcap_path: Path | None = None
    children: list[Child] = []
    stand_in = None
    if cfg.autopilot_sim:
        from stmpc.autopilot_demo import StandIn

        stand_in = StandIn(cfg.scenario, cfg.seed, cfg.extra_autopilot, spawn=spawn_node,
                           ready=_await_ready, finish=_finish)
    try:
        vehicle_args = ["vehicle", *common, *link, "--seed", str(cfg.seed), "--listen", endpoint]
        vehicle_args += stand_in.vehicle_args() if stand_in else []
        if cfg.realtime:
            # no --lead-ms: the vehicle starts from the link's lead and sizes it to the
            # measured round trip; the controller plans over each state's lead
            vehicle_args += ["--realtime", "--time-scale", str(cfg.time_scale)]
        vehicle_args += zconf.get("vehicle", [])
        spawn_node("vehicle", vehicle_args + cfg.extra_vehicle, work, registry=children)
        if cfg.record:
            try:
                import stmpc.logs.recorder  # noqa: F401
            except ImportError:
                pass
            else:
                name = Path(cfg.scenario).stem  # a scenario given as a path: its file name
                mcap_path = out_dir / f"{name}-{cfg.policy}-seed{cfg.seed}.mcap"
                spawn_node("recorder", [
                    "record", "--connect", endpoint, "--out", str(mcap_path), "--force",
                    "--scenario", cfg.scenario, "--policy", cfg.policy, "--seed", str(cfg.seed),
                    "--until-vehicle-leaves", "--print-ready",
                    "--key", str(verify_key),  # public: verifies attestations, signs nothing
                    *zconf.get("recorder", [])], work, registry=children)
                _await_ready(children[-1], 30.0, watch=(children[0],))  # before anyone publishes
        bridges = start_bridges(cfg, endpoint, work, children, zconf, verify_key)
        if stand_in:
            stand_in.start(work, children)
        ctrl_args = ["controller", *common, *link, "--policy", cfg.policy, "--connect", endpoint,
                     "--link-seed", str(1000 + cfg.seed)]
        if cfg.realtime:
            ctrl_args += ["--time-scale", str(cfg.time_scale)]
        ctrl_args += zconf.get("controller", [])
        spawn_node("controller", ctrl_args + cfg.extra_controller, work, registry=children)
        v = _finish(children[0], cfg.timeout_s, watch=tuple(children[1:]))
        # the companion is gone: stop the stand-in now, before it free-runs (its plant
        # drifting in the disturbance) while the controller and the recorder finish
        autopilot = stand_in.finish(v) if stand_in else None
        c = _finish(children[-1], 30.0)
        rec = _finish(children[1], 30.0) if mcap_path is not None else {}
        bridged = {name: _bridge_summary(name, lines) for name, lines in bridges}
    except BaseException:  # Ctrl-C included: stop every child, with signals held meanwhile
        held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            _stop(children)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        raise
    import numpy as np

    from stmpc.model.scenario import load_scenario
    from stmpc.simulate import check_desyncs, check_reported, closed_loop_cost

    scenario = load_scenario(cfg.scenario)
    cost = closed_loop_cost(scenario, np.array(v["states"]), np.array(v["inputs"])) if (
        len(v["states"]) == scenario.run.samples + 1) else float("nan")
    if mcap_path is not None and rec:
        to_vehicle = rec.get("bytes_to_vehicle", 0)
        to_controller = rec.get("bytes_to_controller", 0)
    else:
        to_vehicle, to_controller = c.get("bytes_sent", 0), v.get("bytes_sent", 0)
    return {
        "bridges": bridged,
        "scenario": scenario.name,
        "samples": v["samples"],
        "solves": c["solves"],
        "controller_wakeups": c["wakeups"],
        "bytes_to_vehicle": to_vehicle,
        "bytes_to_controller": to_controller,
        "wall_s": round(v["wall_s"], 4),
        "trigger_times_s": c["trigger_times_s"],
        "mcap": str(mcap_path) if mcap_path is not None else None,
        "policy": c["policy"],
        "in_terminal_set": v["in_terminal_set"],
        "final_state": v["final_state"],
        "dry_samples": v["dry_samples"],
        "link_dropped": c.get("link_dropped", 0) + v.get("link_dropped", 0),
        "realtime": cfg.realtime,
        "lead_ms": v.get("lead_ms", lead) if cfg.realtime else 0,
        "cost": cost,
        "lyapunov_violations": c["lyapunov_violations"],
        "lyapunov_checks": c["lyapunov_checks"],
        "lyapunov_voided": c.get("promises_voided", 0),
        "lyapunov_superseded": c.get("promises_superseded", 0),
        # the certificate's bound at every substep, checked here from both processes' reports
        **check_reported(scenario, v.get("deviations"), c.get("bounds", [])),
        # and the plans' nominals agree (the last 8 plans the controller holds)
        **check_desyncs(v.get("deviations"), c.get("bounds", [])),
        "published_to_vehicle": c["trajectories_sent"] - c.get("link_dropped", 0),
        "published_to_controller": v["frames_sent"] - v["link_dropped"],
        "recorded": rec,
        "vehicle": {k: v[k] for k in ("refused", "accepted", "ignored", "retries",
                                      "failsafe_entries", "transitions")},
        "controller_refused": c["refused"],
        **({"autopilot": autopilot} if autopilot is not None else {}),
    }


def _print_summary(s: dict[str, Any]) -> None:
    total = s["bytes_to_vehicle"] + s["bytes_to_controller"]
    print(f"stmpc demo: scenario {s['scenario']}, policy {s['policy']}, "
          f"{'real time' if s['realtime'] else 'simulated time (lockstep)'}")
    print(f"  samples              {s['samples']}")
    print(f"  OCP solves           {s['solves']}  (periodic MPC would solve {s['samples']})")
    print(f"  controller wake-ups  {s['controller_wakeups']}")
    print(f"  bytes to vehicle     {s['bytes_to_vehicle']}")
    print(f"  bytes to controller  {s['bytes_to_controller']}")
    print(f"  bytes in all         {total}  ({total / s['samples']:.1f} B per sample)")
    print(f"  wall time            {s['wall_s']:.3f} s (after both sessions were up)")
    print(f"  trigger times (s)    {s['trigger_times_s']}")
    print(f"  final state          {[round(v, 3) for v in s['final_state']]}, "
          f"in terminal set: {s['in_terminal_set']}")
    print(f"  bound checks         {s['bound_exceedances']} exceeded of {s['bound_checks']} "
          f"(every substep; on the truth: {s['truth_bound_exceedances']} of "
          f"{s['truth_bound_checks']})")
    print(f"  eq. 24 checks        {s['lyapunov_violations']} violated of "
          f"{s['lyapunov_checks']} ({s['lyapunov_voided']} promises voided, "
          f"{s['lyapunov_superseded']} superseded by an earlier re-plan)")
    print(f"  recording            {s['mcap']}")
    if "autopilot" in s:  # --autopilot-sim
        ap = s["autopilot"]
        print(f"  autopilot (stand-in) {ap['setpoints_sent']} setpoints at "
              f"{ap['setpoint_rate_hz']} Hz, {ap['mode']}, armed {ap['armed']}, "
              f"{ap['timeouts']} timeouts, failsafes {ap['failsafes']}")


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM takes the Ctrl-C path: children stopped, key removed


def run_guarded(run: Callable[[], dict[str, Any]]) -> dict[str, Any] | int:
    """Run a demo with SIGTERM on the Ctrl-C path (children stopped, key removed): its
    summary, or its exit status once the one line saying why is on stderr."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        return run()
    except DemoFailed as exc:
        print(f"stmpc: demo: {exc}", file=sys.stderr)
        return exc.code if exc.code > 0 else 1
    except KeyboardInterrupt:
        print("stmpc: demo: interrupted; all processes stopped", file=sys.stderr)
        return 130


def bridges_from_args(a: argparse.Namespace) -> list[list[str]]:
    """The bridges ``--foxglove`` and ``--gcs`` ask for, as `stmpc foxglove`/`gcs` arguments."""
    bridges = []
    if a.foxglove:
        wait = [] if a.foxglove_wait == 0 else ["--wait-client"]
        bridges.append(["foxglove", "--port", str(a.foxglove_port), *wait])
    if a.gcs:
        bridges.append(["gcs", *(x for e in a.gcs for x in ("--out", e))])
    return bridges


def flags_in_force(a: argparse.Namespace, vehicles: int = 1) -> dict[str, Any]:
    """Every flag of `stmpc demo` as the run applies it (the JSON's ``flags``)."""
    profile = link_in_force(a.scenario, a.link, a.loss)
    return {
        "vehicles": vehicles, "scenario": a.scenario, "policy": a.policy, "seed": a.seed,
        "realtime": a.realtime, "time_scale": a.time_scale, "record": not a.no_record,
        "out": a.out, "key": a.key or "temporary (removed at exit)",
        "recorder_verifies_signatures": not a.no_record, "port": a.port,
        "link": profile.name, "loss": profile.loss, "secure": a.secure,
        "foxglove": {"port": a.foxglove_port, "wait_s": a.foxglove_wait} if a.foxglove else None,
        "gcs": list(a.gcs or []),
    }


def check_demo_flags(a: argparse.Namespace) -> None:
    """Flags that mean nothing without another: refused (CliError), never ignored."""
    if a.foxglove_wait is not None and not a.foxglove:
        raise CliError("--foxglove-wait: waits for a Foxglove client, so only with --foxglove")


def recording_failure(recorded: dict[str, Any]) -> str | None:
    """Why a recording holds no valid frame (the recorder refused every one), else None."""
    if not recorded or recorded.get("verified", 1) > 0:
        return None
    refused = recorded.get("refused") or {}
    why = ", ".join(f"{n} {reason}" for reason, n in sorted(refused.items())) or "none came"
    return f"the recorder kept no valid frame (refused: {why}), so {recorded.get('path')} " \
           "holds nothing of the run"


def cmd_demo(a: argparse.Namespace) -> int:
    """Exit status: 0 the vehicle ended in xi_f and the recording holds the run; 1 it did not,
    or the recorder kept no valid frame (one line says why), or a child failed (its status
    if > 0, its stderr shown); 2 bad input (checked when parsed, before any process starts);
    130 interrupted."""
    if getattr(a, "autopilot_sim", False) and a.realtime:
        raise CliError("--autopilot-sim: the stand-in runs in lockstep; drop --realtime")
    a.policy = a.policy or "structured"
    cfg = DemoConfig(scenario=a.scenario, policy=a.policy, seed=a.seed,
                     realtime=a.realtime,
                     time_scale=a.time_scale, record=not a.no_record, out_dir=a.out,
                     key=a.key, port=a.port, link=a.link, loss=a.loss,
                     secure=getattr(a, "secure", False), bridges=bridges_from_args(a),
                     foxglove_wait_s=a.foxglove_wait,
                     autopilot_sim=getattr(a, "autopilot_sim", False))
    if a.foxglove and a.foxglove_wait != 0:  # the vehicle waits for the controller as long
        wait_s = 1e9 if a.foxglove_wait is None else a.foxglove_wait + 30.0  # as we wait
        cfg.extra_vehicle += ["--wait-controller-s", f"{wait_s:g}"]
    check_demo_flags(a)
    flags = flags_in_force(a)
    summary = run_guarded(lambda: run_demo(cfg))
    if isinstance(summary, int):
        return summary
    summary["flags"] = flags
    if a.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        _print_summary(summary)
    failures = []
    if not summary["in_terminal_set"]:
        v = summary["vehicle"]
        failures.append(f"the vehicle did not reach xi_f (final state "
                        f"{[round(x, 3) for x in summary['final_state']]}, "
                        f"{summary['dry_samples']} dry samples, {v['failsafe_entries']} "
                        "failsafe entries)")
    if (why := recording_failure(summary["recorded"])) is not None:
        failures.append(why)
    if failures:
        print(f"stmpc: demo: {'; '.join(failures)}", file=sys.stderr)
        return 1
    return 0


def demo_key(text: str) -> str:
    """``type=`` for demo --key: a path that does not exist yet (the demo writes a key there,
    and leaves it: the user named it) in an existing directory, or an existing valid key file."""
    if os.path.lexists(text):
        return fleet_key_file(text)
    parent = Path(text).parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: no directory {parent} to write the key in")
    return text


def start_bridges(cfg: DemoConfig, endpoint: str, work: Path, children: list[Child],
                  zconf: dict[str, list[str]] | None = None, key: Path | None = None, *,
                  follow_vehicle: bool = True) -> list[tuple[str, Any]]:
    """Start each bridge and wait for its ready line; its {"listening"} line goes to stderr.

    ``children[0]`` is the process whose end ends the wait (the vehicle; a fleet's router).
    ``follow_vehicle``: the bridge ends when the vehicle leaves (``--until-vehicle-leaves``);
    else the caller stops it (SIGINT) when the run is over. A ``--wait-client`` bridge is
    waited on for ``cfg.foxglove_wait_s`` (None: until a client subscribes); then the
    mission starts without a client (one line on stderr), the bridge still serving. With
    ``key`` (a verify key, protocol.attest) each bridge shows only frames a controller
    attested; without, ``--unverified``."""
    from stmpc.bridges.launch import BridgeFailed, BridgeLines

    out = []
    for args in cfg.bridges:
        child = spawn_node(args[0], [*args, "--connect", endpoint, "--scenario", cfg.scenario,
                                     *(["--until-vehicle-leaves"] if follow_vehicle else []),
                                     "--print-ready",
                                     *(["--key", str(key)] if key else ["--unverified"]),
                                     *(zconf or {}).get(args[0], [])], work,  # --secure: TLS
                           registry=children)
        lines = BridgeLines(child.proc)
        waits_for_client = "--wait-client" in args
        limit_s = cfg.foxglove_wait_s if waits_for_client else None
        deadline = None if limit_s is None else time.monotonic() + limit_s
        timed_out = threading.Event()

        def alive(deadline: float | None = deadline, timed_out: threading.Event = timed_out
                  ) -> bool:
            if deadline is not None and time.monotonic() > deadline:
                timed_out.set()
                return False
            return children[0].proc.poll() is None

        def on_line(o: dict[str, Any], n: str = args[0], waits_for_client: bool = waits_for_client,
                    limit_s: float | None = limit_s) -> None:
            print(f"stmpc demo: {n}: {o.get('url') or ', '.join(o.get('outs', []))}"
                  + (f" (open {o['app_url']})" if o.get("app_url") else ""),
                  file=sys.stderr, flush=True)
            if waits_for_client:
                print("stmpc demo: foxglove: the mission starts once a client subscribes to "
                      "the vehicle's pose" + (" (Ctrl-C to stop)" if limit_s is None else
                                              f", or in {limit_s:g} s without one"),
                      file=sys.stderr, flush=True)

        # a client may take as long as the user likes; the alive() deadline ends a limited wait
        timeout_s = math.inf if waits_for_client else cfg.timeout_s
        try:
            lines.wait_ready(timeout_s, on_line, alive=alive)
        except BridgeFailed as exc:
            if timed_out.is_set() and child.proc.poll() is None:
                print(f"stmpc demo: foxglove: no client subscribed within {limit_s:g} s; "
                      "the mission starts without one (a client that connects sees the rest)",
                      file=sys.stderr, flush=True)
            elif (code := children[0].proc.poll()) is not None:
                raise DemoFailed(children[0].name, code or 1,
                                 f"(ended while {args[0]} waited to be ready)\n"
                                 + children[0].stderr()) from None
            else:
                raise DemoFailed(args[0], exc.code, f"{exc}\n{child.stderr()}") from None
        out.append((args[0], lines))
    return out


def _bridge_summary(name: str, lines: Any) -> dict[str, Any]:
    from stmpc.bridges.launch import BridgeFailed

    try:
        return dict(lines.summary(30.0))
    except BridgeFailed as exc:
        raise DemoFailed(name, exc.code, str(exc)) from None


def add_demo_parser(sub: Any) -> None:
    d = sub.add_parser("demo", help="vehicle + controller + recorder over Zenoh on loopback")
    d.add_argument("--scenario", default="seed", type=scenario_name,
                   help="scenario: a preset name (seed, current, ...) or a TOML file "
                        "(model/scenarios)")
    d.add_argument("--policy", default=None, type=policy_name,
                   help="trigger rule (default: structured; tube with --vehicles N > 1, as "
                        "the fleet controller)")
    d.add_argument("--seed", type=node_seed, default=0,
                   help="disturbance seed (a fleet: seeds SEED..SEED+N-1)")
    d.add_argument("--realtime", action="store_true",
                   help="wall clock instead of lockstep simulated time")
    d.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="real time: wall seconds per simulated second")
    d.add_argument("--no-record", action="store_true",
                   help="run without the recorder (no MCAP file)")
    d.add_argument("--out", default="runs", type=output_dir,
                   help="directory for the recording (default runs)")
    d.add_argument("--key", default=None, type=demo_key,
                   help="signing key file (made there if missing; default: a temporary one, "
                        "removed at exit)")
    d.add_argument("--port", type=port, default=None,
                   help="TCP port on 127.0.0.1 for the bus (default: a free one)")
    d.add_argument("--link", default=None, type=link_preset,
                   help="link preset between the processes, e.g. acoustic-400 (model.link)")
    d.add_argument("--loss", type=probability, default=0.0, help="loss rate of the link, in [0, 1)")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.add_argument("--secure", action="store_true",
                   help="mutual TLS (certificates made for the run) and an ACL on every role")
    d.add_argument("--foxglove", action="store_true",
                   help="serve the run live to Foxglove (stmpc foxglove, loopback); the run "
                        "starts once a client subscribes to the vehicle's pose (see "
                        "--foxglove-wait)")
    d.add_argument("--foxglove-port", type=server_port, default=8765,
                   help="the Foxglove server's port (0: any free port)")
    d.add_argument("--foxglove-wait", type=nonneg_float, default=None, metavar="S",
                   help="with --foxglove: wait at most S seconds for a client before the "
                        "mission starts, then start without one (default: wait until a client "
                        "subscribes, Ctrl-C to stop; 0: start at once, a client that connects "
                        "later sees the rest live)")
    d.add_argument("--autopilot-sim", action="store_true",
                   help="the vehicle commands a stand-in ArduSub over MAVLink (docs/autopilot.md)")
    d.add_argument("--gcs", action="append", default=None, type=mavlink_endpoint,
                   metavar="ENDPOINT", help="also serve MAVLink common there (stmpc gcs)")
    d.set_defaults(func=cmd_demo)

