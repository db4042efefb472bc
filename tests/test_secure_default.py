"""Secure by default: loopback listeners, ZENOH_CONFIG as Zenoh's tools take it, and the
`--secure` deployment (mutual TLS + ACL) doing exactly what the plain one does."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from stmpc.bus.transport import TransportOptions, zenoh_config


def _listening(pid: int) -> list[str]:
    """'proto address:port' of every listening TCP socket and every UDP socket of ``pid``,
    from /proc (the socket inodes among its file descriptors, looked up in /proc/net)."""
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        return []
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[9] not in inodes or (proto.startswith("tcp") and f[3] != "0A"):  # 0A: LISTEN
                continue
            addr, port = f[1].split(":")
            if len(addr) == 8:
                ip = ".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0))
            else:
                ip = "::1" if addr == "00000000000000000000000001000000" else addr
            out.append(f"{proto} {ip}:{int(port, 16)}")
    return out


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def test_a_default_demo_listens_on_loopback_only(tmp_path: Path) -> None:
    demo = subprocess.Popen([sys.executable, "-m", "stmpc.cli", "demo", "--realtime",
                             "--time-scale", "0.1", "--out", str(tmp_path), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: dict[int, list[str]] = {}
    tick = threading.Event()
    try:
        # wait (bounded) until the three children each listen on something
        for _ in range(600):
            for child in _children(demo.pid):
                sockets = _listening(child)
                if sockets:
                    seen[child] = sockets
            if len(seen) >= 3 or demo.poll() is not None:
                break
            tick.wait(0.05)
        out, err = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    assert demo.returncode == 0, err
    assert len(seen) == 3, seen  # vehicle, recorder, controller
    for sockets in seen.values():
        for s in sockets:
            assert s.startswith("tcp ") and " 127.0.0.1:" in s, seen  # no UDP, no [::] or *
    assert json.loads(out)["in_terminal_set"]


def test_zenoh_config_env_is_read_and_its_mode_kept(tmp_path: Path, monkeypatch) -> None:
    conf = tmp_path / "z.json5"
    conf.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:9"]}, '
                    'scouting: {multicast: {enabled: false}}}')
    monkeypatch.setenv("ZENOH_CONFIG", str(conf))
    c = zenoh_config(TransportOptions())
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(zenoh_config(TransportOptions(mode="peer")).get_json("mode")) == "peer"
    monkeypatch.delenv("ZENOH_CONFIG")
    assert json.loads(zenoh_config(TransportOptions()).get_json("mode")) == "peer"


def test_a_config_file_does_not_turn_multicast_scouting_back_on(tmp_path: Path) -> None:
    """With any --zenoh-config file the node opened Zenoh's multicast
    scouting (UDP on every interface) again; only a file that configures it gets it."""
    plain = tmp_path / "peer.json5"
    plain.write_text('{mode: "peer"}')
    c = zenoh_config(TransportOptions(config_file=str(plain)))
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    wants = tmp_path / "scouting.json5"
    wants.write_text('{mode: "peer", scouting: {multicast: {enabled: true}}}')
    c = zenoh_config(TransportOptions(config_file=str(wants)))
    assert json.loads(c.get_json("scouting/multicast/enabled")) is True


def test_a_connecting_peer_listens_on_loopback_not_all_interfaces() -> None:
    c = zenoh_config(TransportOptions(connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    c = zenoh_config(TransportOptions(listen=("tcp/127.0.0.1:7999",)))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


def _demo(tmp: Path, *extra: str) -> dict:
    p = subprocess.run([sys.executable, "-m", "stmpc.cli", "demo", "--json", "--out", str(tmp),
                        *extra], capture_output=True, text=True, timeout=180, check=False)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_a_tls_run_equals_the_plain_run(tmp_path: Path) -> None:
    pytest.importorskip("cryptography")
    from tests.procs import free_port

    plain = _demo(tmp_path / "plain")
    # with a bridge: under --secure it is an observer identity of its own (bus.tls)
    tls = _demo(tmp_path / "tls", "--secure", "--gcs", f"udpout:127.0.0.1:{free_port()}")
    for k in ("samples", "solves", "trigger_times_s", "final_state", "in_terminal_set",
              "bytes_to_vehicle", "bytes_to_controller", "dry_samples"):
        assert tls[k] == plain[k], k
    assert tls["recorded"]["verified"] == plain["recorded"]["verified"] > 0
    assert tls["recorded"]["refused"] == {} and tls["in_terminal_set"]
    heard = tls["bridges"]["gcs"]["heard"]["auv1"]
    # the bridge, an observer with a certificate of its own, hears the run (it may miss the
    # last status as it leaves); without a certificate from the CA it would hear nothing
    assert heard["frames"] >= tls["recorded"]["verified"] - 2 and heard["solves"] >= 1


def test_secure_acl_keeps_an_insider_account_out(tmp_path: Path) -> None:
    """mTLS + ACL: an identity from the same CA that is not the controller reaches nothing;
    a certificate from another CA gets no transport at all."""
    import zenoh

    from stmpc.bus.tls import secure_session_config, write_certificates, write_secure_deployment
    from stmpc.bus.transport import Keys
    from tests.procs import free_port

    keys = Keys()
    ep = f"tls/127.0.0.1:{free_port()}"
    paths = write_secure_deployment(tmp_path, ep, extra_identities=["intruder"])
    other = write_certificates(tmp_path / "other", roles=["controller"])["controller"]

    def cfg(p: Path) -> zenoh.Config:
        return zenoh.Config.from_file(str(p))

    vehicle, controller = zenoh.open(cfg(paths["vehicle"])), zenoh.open(cfg(paths["controller"]))
    intruder = zenoh.open(cfg(paths["intruder"]))
    stranger = zenoh.open(zenoh.Config.from_json5(json.dumps(secure_session_config(
        "controller", other, listen=[], connect=[ep], keys=keys))))
    got: dict[bytes, threading.Event] = {b: threading.Event() for b in (b"ctl", b"in", b"st")}
    try:
        vehicle.declare_subscriber(keys.trajectory,
                                   lambda s: got.get(s.payload.to_bytes(), threading.Event()).set())
        block = zenoh.CongestionControl.BLOCK
        pubs = [(s.declare_publisher(keys.trajectory, congestion_control=block), b)
                for s, b in ((controller, b"ctl"), (intruder, b"in"), (stranger, b"st"))]
        for _ in range(100):  # until the genuine controller's sample arrives (the witness)
            for pub, payload in pubs:
                pub.put(payload)
            if got[b"ctl"].wait(0.1):
                break
        for pub, payload in pubs:  # once more after the witness, in order on each link
            pub.put(payload)
        assert got[b"ctl"].is_set()
        controller.put(keys.trajectory, b"ctl")
        assert not got[b"in"].is_set() and not got[b"st"].is_set()
        assert stranger.info.peers_zid() == []
    finally:
        for s in (stranger, intruder, controller, vehicle):
            s.close()
