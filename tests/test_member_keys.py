"""Each fleet member holds only its own keys (protocol.keyring), and a vehicle only its own:
the files, their refusals, and real members and a real vehicle that run on them alone."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from stmpc.protocol import derive_key, generate_key, load_key
from stmpc.protocol.attest import attest_seed
from stmpc.protocol.errors import LocalProtocolError
from stmpc.protocol.keyring import (
    load_controller_keyring,
    load_vehicle_lease,
    write_group_vehicle_key,
    write_member_key,
)
from stmpc.protocol.keys import write_vehicle_key
from stmpc.protocol.member import (
    Announcement,
    BadAnnouncement,
    MemberKeys,
    assign,
    decode_announcement,
    encode_announcement,
)


def _stmpc(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stmpc.cli", *args], cwd=cwd, check=False,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def fleet_key(tmp_path: Path) -> bytes:
    generate_key(tmp_path / "fleet.key")
    return load_key(tmp_path / "fleet.key")


def test_a_member_file_holds_its_own_keys_and_no_other(tmp_path: Path, fleet_key: bytes) -> None:
    path = write_member_key(tmp_path / "c1.key", fleet_key, "c1", ["c2"], ["auv1", "auv2"])
    assert path.stat().st_mode & 0o777 == 0o600
    text = path.read_text()
    assert fleet_key.hex() not in text
    assert attest_seed(fleet_key, "c2").hex() not in text  # a peer's seed: never
    ring = load_controller_keyring(path, "c1")
    assert ring.vehicles == {"auv1", "auv2"}
    assert ring.uplink("auv1") == derive_key(fleet_key, "auv1", "uplink")
    assert ring.downlink("auv2", "c1") == derive_key(fleet_key, "auv2", "downlink", "c1")
    assert ring.downlink("auv2", "c2") is None  # it signs as itself only
    assert ring.uplink("auv3") is None and ring.downlink("auv3", "c1") is None
    assert ring.attest_seed("c1") == attest_seed(fleet_key, "c1")
    with pytest.raises(LocalProtocolError, match="the key file of member c1, not of c2"):
        load_controller_keyring(path, "c2")
    with pytest.raises(LocalProtocolError, match="only `stmpc controller` takes it"):
        load_key(path)


def test_a_member_file_verifies_its_group_and_signs_for_itself_only(
        tmp_path: Path, fleet_key: bytes) -> None:
    ring = load_controller_keyring(
        write_member_key(tmp_path / "c1.key", fleet_key, "c1", ["c1", "c2"], ["auv1"]), "c1")
    everyone = MemberKeys(fleet_key)  # the issuer: signs as anyone
    for cid, ok in (("c1", True), ("c2", True), ("c3", False), ("", False)):
        frame = encode_announcement(Announcement(cid, 1, 1, 0), everyone)
        if ok:
            assert decode_announcement(frame, ring.member_keys).controller_id == cid
        else:  # validly signed, by a member its file does not name: not in its view
            with pytest.raises(BadAnnouncement):
                decode_announcement(frame, ring.member_keys)
    own = encode_announcement(Announcement("c1", 1, 2, 0), ring.member_keys)
    assert decode_announcement(own, everyone).controller_id == "c1"
    with pytest.raises(LocalProtocolError, match="no announcement key for member 'c2'"):
        encode_announcement(Announcement("c2", 1, 1, 0), ring.member_keys)


@pytest.mark.parametrize(("edit", "fragment"), [
    (lambda t: t.replace("seed ", "seed x"), ":2: not `seed HEX64`"),
    (lambda t: t + "vehicle auv1 " + "0" * 64 + " " + "0" * 64 + "\n", "a vehicle twice"),
    (lambda t: "\n".join(ln for ln in t.splitlines() if not ln.startswith("seed")) + "\n",
     "no `seed` line"),
    (lambda t: t.replace("stmpc-member-key v1 c1", "stmpc-member-key v1 c*"), "controller id"),
    (lambda t: t.replace("member c2 ", "member c2 " + "ab" * 32 + " #"), ":3: not"),
    (lambda t: re.sub(r"member c1 [0-9a-f]{64}", "member c1 " + "ab" * 32, t),
     "not its seed's public key"),
    (lambda t: t + "member c2 " + "ab" * 32 + "\n", "a member or a vehicle twice"),
    (lambda t: t + "vehicle a/b " + "0" * 64 + " " + "0" * 64 + "\n", "a vehicle id outside"),
])
def test_a_damaged_member_file_is_refused_in_one_line(tmp_path: Path, fleet_key: bytes,
                                                      edit: Any, fragment: str) -> None:
    path = write_member_key(tmp_path / "c1.key", fleet_key, "c1", ["c2"], ["auv1"])
    bad = tmp_path / "bad.key"
    generate_key(bad, key=bytes(32))
    bad.write_text(edit(path.read_text()))
    with pytest.raises(LocalProtocolError, match=fragment.replace("*", r"\*")) as exc:
        load_controller_keyring(bad, "c1")
    assert str(exc.value).startswith(str(bad)) and "\n" not in str(exc.value)


def test_a_member_file_others_can_read_is_refused(tmp_path: Path, fleet_key: bytes) -> None:
    path = write_member_key(tmp_path / "c1.key", fleet_key, "c1", [], ["auv1"])
    path.chmod(0o644)
    out = _stmpc("controller", "--fleet", "--key", str(path), "--controller-id", "c1",
                 cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "mode 0644 lets group or others access the key" in out.stderr


def test_a_vehicle_file_names_its_members_and_keeps_its_first_line(
        tmp_path: Path, fleet_key: bytes) -> None:
    plain = write_vehicle_key(tmp_path / "plain.key", fleet_key, "auv1")
    grouped = write_group_vehicle_key(tmp_path / "auv1.key", fleet_key, "auv1", ["c1", "c2"])
    assert grouped.read_bytes().startswith(plain.read_bytes())  # the same first line
    assert load_vehicle_lease(plain, "auv1") is None  # no member: the lone controller only
    held = load_vehicle_lease(grouped, "auv1")
    assert held is not None
    downlink, keys = held
    for cid in ("c1", "c2", ""):
        assert downlink(cid) == derive_key(fleet_key, "auv1", "downlink", cid)
    assert downlink("c3") is None
    assert keys.named == {"c1", "c2"}
    # a `member -` line is the first line's own key, or the file is refused
    lines = grouped.read_text().splitlines()
    bad = tmp_path / "bad.key"
    generate_key(bad, key=bytes(32))
    bad.write_text("\n".join([*lines, "member - " + "ab" * 32 + " " + "cd" * 32]) + "\n")
    with pytest.raises(LocalProtocolError, match="not a line"):
        load_vehicle_lease(bad, "auv1")
    assert fleet_key.hex() not in grouped.read_text()


def test_keygen_member_writes_the_group(tmp_path: Path, fleet_key: bytes) -> None:
    out = _stmpc("keygen", "--member", "c1", "fleet.key", "c1.key", "--controller-id", "c2",
                 "--fleet-sim-vehicles", "3", "--vehicle", "boat", cwd=tmp_path)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    ring = load_controller_keyring(tmp_path / "c1.key", "c1")
    assert ring.vehicles == {"auv1", "auv2", "auv3", "boat"}
    assert ring.member_keys.named == {"c1", "c2"}
    for argv, fragment in [
        (["--member", "c1", "fleet.key", "x.key"], "no vehicle to serve"),
        (["--member", "c1", "fleet.key", "fleet.key", "--vehicle", "a"], "is FLEET_KEY itself"),
        (["--member", "c1", "fleet.key", "c1.key", "--vehicle", "a"], "file exists"),
        (["--member", "c/1", "fleet.key", "y.key", "--vehicle", "a"], "controller id"),
    ]:
        out = _stmpc("keygen", *argv, cwd=tmp_path)
        assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
        assert out.stderr.startswith("stmpc: keygen: ") and fragment in out.stderr, out.stderr


@pytest.mark.parametrize(("argv", "fragment"), [
    (["controller", "--fleet", "--key", "c1.key", "--controller-id", "c2"],
     "the key file of member c1, not of c2 (--controller-id)"),
    (["controller", "--key", "c1.key"], "the key file of member c1; the lone controller"),
    (["fleet-sim", "--key", "c1.key"], "one fleet member's key file (stmpc keygen --member)"),
    (["demo", "--key", "c1.key"], "one fleet member's key file"),
    (["vehicle", "--key", "c1.key"], "one fleet member's key file"),
    (["record", "--key", "c1.key"], "a fleet member's signing key, not a verify key"),
    (["gcs", "--key", "c1.key"], "a fleet member's signing key, not a verify key"),
    (["keygen", "--derive", "auv1", "c1.key", "x.key"], "one fleet member's key file"),
])
def test_a_member_file_goes_to_its_member_only(tmp_path: Path, fleet_key: bytes,
                                               argv: list[str], fragment: str) -> None:
    write_member_key(tmp_path / "c1.key", fleet_key, "c1", ["c2"], ["auv1"])
    out = _stmpc(*argv, cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith(f"stmpc: {argv[0]}: ") and fragment in out.stderr, out.stderr


# -- real processes: two members and one vehicle, none holding the fleet key -----------------

def test_members_and_a_vehicle_on_their_own_files_fail_over_without_double_control(
        tmp_path: Path) -> None:
    """Router, members c1 and c2 (each `controller --fleet` on its own member file), and
    `stmpc vehicle` on its own key file naming both: the vehicle runs under their leases. Its
    holder is killed (SIGKILL) once it has sent a second plan; the other member takes the
    lease and the vehicle ends in xi_f, with plans accepted from both and never from two in
    one sample. No process but the issuer here ever reads the fleet key."""
    from stmpc.demo import spawn_node
    from tests.procs import wait_in_stderr
    from tests.test_fleet import Fleet

    f = Fleet(tmp_path)  # its fleet.key is the issuer's: the nodes get their own files
    try:
        fleet = load_key(f.key)
        files = {c: write_member_key(tmp_path / f"{c}.key", fleet, c, ["c1", "c2"], ["auv1"])
                 for c in ("c1", "c2")}
        own = write_group_vehicle_key(tmp_path / "auv1.key", fleet, "auv1", ["c1", "c2"])
        holder = assign("auv1", ["c1", "c2"])
        other = "c2" if holder == "c1" else "c1"
        f.start_router()
        members = {c: f._spawn(f"controller-{c}", [
            "controller", "--fleet", "--key", str(files[c]), *f.client(), "--controller-id",
            c, "--runs", "1", "--time-scale", "0.2", "--until-idle", "5"])
            for c in ("c1", "c2")}
        for c in members.values():
            wait_in_stderr(c, "announced", 60)
        v = spawn_node("vehicle", ["vehicle", "--key", str(own), *f.client(), "--realtime",
                                   "--time-scale", "0.2"], tmp_path)
        f.children.append(v)
        wait_in_stderr(v, f"members ['c1', 'c2']; lease holder {holder}", 60)
        wait_in_stderr(members[holder], "under way", 90)
        members[holder].proc.kill()
        killed_at = time.time()
        report = f.result(v, 180)
        f.result(members[other], 60)
    finally:
        f.close()
    for c in ("c1", "c2", "auv1"):
        assert str(f.key) not in " ".join(map(str, members.get(c, v).proc.args))
    assert report["in_terminal_set"], report
    lease = report["lease"]
    assert lease["holder"] == other and lease["double_control"] == 0, lease
    # (>= 1, not 2: the second plan is on its way when the holder is killed, and the vehicle
    # may hear the router drop the holder's token before it; then that plan is refused)
    assert lease["accepted_by"].get(holder, 0) >= 1, lease
    assert lease["accepted_by"].get(other, 0) >= 1, lease
    assert any(h[0] >= killed_at - 0.5 and h[1] == other for h in lease["history"]), lease
