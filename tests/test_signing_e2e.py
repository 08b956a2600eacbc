"""MAVLink 2 signing end to end (docs/signing.md): ``wary sitl`` and ``wary companion`` share one
key file, real processes on 127.0.0.1.  While the companion flies its mission, a forged pymavlink
sender (unsigned; signed with a wrong key and a far-future timestamp on the companion's own
stream ids; a replayed and a stale frame signed with the right key) sends setpoints, commands,
mode changes, parameter writes and a new signing key: the vehicle obeys none of them and counts
each, and the companion's signed flight goes on to its goal.  A companion with the wrong key, or
facing an unsigned vehicle, stops with a clear error; key garbage is one line and exit 2."""

from __future__ import annotations

import collections
import math
import os
import stat
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.artifact import load_certificate
from companion.flightlog import read_log
from companion.mavlink import signing as csigning
from companion.mavlink.heartbeat import Heartbeat
from companion.mavlink.link import Link, LinkSettings
from companion.scenario import load_scenario
from frames import enu_to_ned
from sitl import signing as ssigning
from sitl.mavlink_endpoint import mavutil_v2
from sitl.px4_modes import MAIN_AUTO, SUB_AUTO_LAND, SUB_AUTO_LOITER, FlightMode, encode
from tests.gcs_observer import GcsObserver
from tests.netutil import wait_until
from tools.cli import main
from tools.demo import Rig

SCENARIO = "demo-crossing"  # start (-1.5, 0.8), 0.25 m/s
ALT_M = 0.8  # a low flight: shorter takeoff and landing
GOAL_ENU_M = (-0.3, 0.8, ALT_M)  # 1.2 m east of the start: ~5 s of mission to forge in
FORGED_TARGET_ENU_M = (1.5, -0.9, 0.3)  # where the forged setpoints try to send the vehicle
COMPANION_IDS = (1, 191)  # the companion's system / component (MAV_COMP_ID_ONBOARD_COMPUTER)
REPEATS = 3
EPOCH_2015_S = 1420070400


def _now_10us() -> int:
    return int((time.time() - EPOCH_2015_S) * 100_000)


def _config(tmp_path: Path, key_name: str, autopilot_timeout_s: float = 60.0) -> Path:
    cfg = tmp_path / "signed.toml"
    cfg.write_text(
        f'drone_id = "d0"\nscenario = "{SCENARIO}"\n'
        f'[mavlink]\nautopilot_timeout_s = {autopilot_timeout_s}\nsigning_key_file = "{key_name}"\n'
        f"[flight]\ngoal = {list(GOAL_ENU_M)}\ntakeoff_alt_m = {ALT_M}\nwait_for_person_s = 0.0\n"
        "hold_at_goal_s = 0.5\n"
    )
    return cfg


# -- the forger ----------------------------------------------------------------------------------


def _forged_messages(mav: Any) -> list[tuple[str, Any]]:
    """Every kind of message that could move the vehicle or change it, addressed to (1, 1)."""
    n, e, d = (float(v) for v in enu_to_ned(FORGED_TARGET_ENU_M))
    nan = math.nan
    pos_only = 0b110111111000  # position, no velocity/acceleration/yaw
    return [
        ("SET_POSITION_TARGET_LOCAL_NED", mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, pos_only, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)),
        ("COMMAND_LONG", mav.command_long_encode(  # disarm, forced
            1, 1, 400, 0, 0.0, 21196.0, nan, nan, nan, nan, nan)),
        ("COMMAND_LONG", mav.command_long_encode(  # DO_SET_MODE: AUTO.LOITER
            1, 1, 176, 0, 1.0, float(MAIN_AUTO), float(SUB_AUTO_LOITER), nan, nan, nan, nan)),
        ("COMMAND_LONG", mav.command_long_encode(1, 1, 21, 0, *([nan] * 7))),  # NAV_LAND
        ("COMMAND_INT", mav.command_int_encode(1, 1, 1, 21, 0, 0, nan, nan, nan, nan, 0, 0, nan)),
        ("SET_MODE", mav.set_mode_encode(1, 1, encode(MAIN_AUTO, SUB_AUTO_LAND))),
        ("PARAM_SET", mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.1, 9)),
        ("SETUP_SIGNING", mav.setup_signing_encode(1, 1, [7] * 32, _now_10us())),
    ]  # fmt: skip


def _sender(port: int, src: tuple[int, int], key: bytes | None = None, link_id: int = 0,
            timestamp_10us: int | None = None) -> Any:  # fmt: skip
    conn = mavutil_v2().mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=src[0], source_component=src[1]
    )
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, link_id=link_id,
                           initial_timestamp=timestamp_10us)  # fmt: skip
    return conn


def _forge(port: int, key: bytes) -> tuple[collections.Counter[str], dict[str, int]]:
    """Send the forged messages; returns what was sent (guarded messages by type) and by how."""
    sent: collections.Counter[str] = collections.Counter()
    how: dict[str, int] = collections.Counter()
    wrong = os.urandom(32)
    senders = [
        ("unsigned", _sender(port, (255, 190))),
        ("unsigned_as_companion", _sender(port, COMPANION_IDS)),
    ]
    # a wrong key on the companion's own ids, far in the future, on the first link ids: with
    # pymavlink's own check this would have blocked the companion's stream (docs/signing.md)
    future = _now_10us() + 86_400 * 100_000
    for link_id in range(3):
        senders.append((f"wrong_key_link{link_id}",
                        _sender(port, COMPANION_IDS, wrong, link_id, future)))  # fmt: skip
    try:
        for _ in range(REPEATS):
            for label, conn in senders:
                for name, msg in _forged_messages(conn.mav):
                    conn.mav.send(msg)
                    sent[name] += 1
                    how["bad_signature" if label.startswith("wrong") else "unsigned"] += 1
                    time.sleep(0.002)
        # the right key, but a replay: the same signed frame twice (a harmless request), and a
        # new stream whose timestamp is two minutes old
        keyed = _sender(port, (255, 190), key, link_id=9)
        req = keyed.mav.command_long_encode(1, 1, 512, 0, 148.0, *([0.0] * 6))  # AUTOPILOT_VERSION
        frame = req.pack(keyed.mav)
        keyed.write(frame)
        time.sleep(0.05)
        keyed.write(frame)
        sent["COMMAND_LONG"] += 1
        how["replayed"] += 1
        stale = _sender(
            port, (255, 190), key, link_id=10, timestamp_10us=_now_10us() - 120 * 100_000
        )
        stale.mav.send(stale.mav.command_long_encode(1, 1, 21, 0, *([math.nan] * 7)))  # land
        sent["COMMAND_LONG"] += 1
        how["stale_stream"] += 1
        for c in (keyed, stale):
            c.close()
    finally:
        for _, conn in senders:
            conn.close()
    return sent, dict(how)


# -- the flight ----------------------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.slow
def test_signed_flight_refuses_forged_unsigned_wrong_key_and_replayed_messages(tmp_path):
    key_file = tmp_path / "wary.key"
    assert main(["companion", "--make-key", str(key_file)]) == 0
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    key = csigning.load_key_file(key_file)
    assert ssigning.load_key(key_file) == key  # the SITL reads the same file
    sc = load_scenario(SCENARIO)
    rig = Rig(sc, tmp_path, config=str(_config(tmp_path, "wary.key")), signed=False)  # its key
    port = rig.mav_port
    seen: dict[str, Any] = {}
    observer = None
    try:
        rig.start_sitl("--mavlink", f"udpin:127.0.0.1:{port}", "--sign-key", str(key_file))
        rig.start_companion("--mavlink", f"udpout:127.0.0.1:{port}")
        observer = GcsObserver(port)  # unsigned, as a ground station without the key
        assert rig.wait_phase("mission", 120.0), rig.companion.lines  # type: ignore[union-attr]
        seen["param_before"] = observer.read_param("COM_OF_LOSS_T")
        seen["t0"] = time.time()
        seen["sent"], seen["how"] = _forge(port, key)
        time.sleep(2.0)  # two heartbeats at least after the last forged frame
        seen["t1"] = time.time()
        seen["param_after"] = observer.read_param("COM_OF_LOSS_T")
        assert rig.companion is not None
        seen["companion_exit"] = rig.companion.wait(60.0)
        assert rig.sitl is not None
        rig.sitl.stop()
        counters = rig.sitl_counters()
    finally:
        if observer is not None:
            observer.close()
        rig.close()
    summary = rig.companion_summary()
    sent, how = seen["sent"], seen["how"]
    print("\nsent:", dict(sent), how, "\nSITL:", {k: v for k, v in counters.items()
          if k.startswith("signing")}, "\ncompanion:", summary.get("signing"))  # fmt: skip

    # the vehicle refused every forged message, and counted each by type and by reason
    assert counters["signing_refused_by_type"] == dict(sent)
    reasons = counters["signing_refused_by_reason"]
    assert reasons.get("bad_signature", 0) == how["bad_signature"]
    assert reasons.get("replayed", 0) == 1 and reasons.get("stale_stream", 0) == 1
    assert observer.acks.count(512) == 1  # the first (genuine) copy of the replayed frame
    # state unchanged: armed and in offboard throughout the attack and a second after it
    during = [(h.armed, h.custom_mode) for h in observer.heartbeats(seen["t0"], seen["t1"])]
    assert len(during) >= 2 and all(a and m == FlightMode.OFFBOARD.custom_mode for a, m in during)
    assert seen["param_before"] is not None and seen["param_after"] == seen["param_before"]
    # the position followed the companion's setpoints within the tracking bound E, nowhere near
    # the forged target
    bound_m = np.asarray(load_certificate().bound_m)
    recs = list(read_log(rig.log_path))
    sp = [(r.log_time_ns * 1e-9, r.data["p"]) for r in recs if r.topic == "/setpoint"]
    tel = [(r.log_time_ns * 1e-9, r.data["p"]) for r in recs if r.topic == "/telemetry"]
    sp_t = np.asarray([t for t, _ in sp])
    sp_p = np.asarray([p for _, p in sp])
    win = [(t, np.asarray(p)) for t, p in tel if seen["t0"] <= t <= seen["t1"]]
    assert len(win) > 20
    dev = np.asarray([np.abs(p - sp_p[max(0, np.searchsorted(sp_t, t) - 1)]) for t, p in win])
    print("max |telemetry - setpoint| during the attack:", dev.max(axis=0), "E:", bound_m)
    assert np.all(dev.max(axis=0) <= bound_m + 0.02)
    assert min(np.linalg.norm(p - FORGED_TARGET_ENU_M) for _, p in win) > 1.5
    assert counters.get("bound_violations", 0) == 0
    # ... and the signed flight went on: no heartbeat lost, goal reached, landed, clean exit
    assert seen["companion_exit"] == 0
    assert summary["heartbeat_losses"] == 0 and summary["reached_goal"]
    assert summary["signing"]["bad_signature"] == 0  # everything the SITL sent was signed
    final = np.asarray(tel[-1][1])
    assert np.linalg.norm(final[:2] - GOAL_ENU_M[:2]) < 0.15 and final[2] < 0.1


@pytest.mark.network
@pytest.mark.slow
def test_companion_with_another_key_cannot_fly_the_vehicle(tmp_path):
    csigning.make_key_file(tmp_path / "ours.key")
    csigning.make_key_file(tmp_path / "theirs.key")
    (tmp_path / "ours.key").chmod(0o644)  # readable by everyone: the companion warns
    rig = Rig(load_scenario(SCENARIO), tmp_path,
              config=str(_config(tmp_path, "ours.key", autopilot_timeout_s=3.0)),
              signed=False)  # fmt: skip
    try:
        rig.start_sitl("--sign-key", str(tmp_path / "theirs.key"))
        comp = rig.start_companion()
        rc = comp.wait(60.0)
        assert rig.sitl is not None
        rig.sitl.stop()
        counters = rig.sitl_counters()
    finally:
        rig.close()
    err = (tmp_path / "companion.stderr").read_text()
    assert "is accessible by other users (mode 0644)" in err and "chmod 600" in err, err
    assert rc == 1, comp.lines
    line = next(s for s in comp.lines if "error:" in s)
    print("\n" + line)
    assert "no autopilot heartbeat" in line and "missing or wrong signature" in line, line
    assert "ours.key" in line
    # every frame of the vehicle (heartbeats, telemetry streams) was dropped: > 100 in 3 s
    assert rig.companion_summary()["signing"]["bad_signature"] > 100
    # the vehicle was never commanded: no command, no setpoint reached it
    assert counters.get("commands", 0) == 0 and counters.get("setpoints_accepted", 0) == 0


# -- the signature check itself (no processes) ---------------------------------------------------


def _signed_frame(key: bytes, src: tuple[int, int], link_id: int, ts: int) -> bytes:
    conn = _sender(9, src, key, link_id, ts)  # never sends
    try:
        return bytes(conn.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(conn.mav))
    finally:
        conn.close()


@pytest.mark.parametrize("side", ["companion", "sitl"])
def test_a_forged_future_timestamp_cannot_block_the_genuine_stream(side):
    """pymavlink 2.4.50 records a stream's timestamp before checking the signature; ours checks
    the signature first, so the genuine sender's next frame is still accepted."""
    key, wrong = os.urandom(32), os.urandom(32)
    now = _now_10us()
    receiver = _sender(9, (1, 1), key, 0, now)
    try:
        mav = receiver.mav
        if side == "companion":
            counts: dict[str, int] = {}
            csigning.install(receiver, key, counts)
        else:
            policy = ssigning.SigningPolicy()
            ssigning.enable(receiver, key, policy)
            counts = policy.signature_refused  # type: ignore[assignment]

        def check(frame: bytes, src: tuple[int, int] = COMPANION_IDS) -> bool:
            return bool(mav.check_signature(bytearray(frame), *src))

        assert check(_signed_frame(key, COMPANION_IDS, 0, now + 10))
        forged = _signed_frame(wrong, COMPANION_IDS, 0, now + 86_400 * 100_000)
        assert not check(forged)
        genuine = _signed_frame(key, COMPANION_IDS, 0, now + 20)
        assert check(genuine)
        assert not check(genuine)  # the same frame again is a replay
        assert not check(_signed_frame(key, (1, 7), 0, now - 120 * 100_000), (1, 7))  # stale
        assert check(_signed_frame(key, (1, 8), 0, now - 30 * 100_000), (1, 8))  # within a minute
        assert dict(counts) == {"bad_signature": 1, "replayed": 1, "stale_stream": 1}
        tampered = bytearray(_signed_frame(key, COMPANION_IDS, 0, now + 30))
        tampered[12] ^= 1  # one payload bit
        assert not check(bytes(tampered))
    finally:
        receiver.close()


def test_pymavlinks_own_check_lets_a_forged_timestamp_block_the_stream():
    """Why both sides replace ``MAVLink.check_signature`` (docs/signing.md).  If this fails,
    pymavlink checks in the specification's order now and the replacement could go."""
    key, wrong = os.urandom(32), os.urandom(32)
    now = _now_10us()
    receiver = _sender(9, (1, 1), key, 0, now)
    try:
        mav = receiver.mav
        assert mav.check_signature(bytearray(_signed_frame(key, COMPANION_IDS, 0, now + 10)),
                                   *COMPANION_IDS)  # fmt: skip
        forged = _signed_frame(wrong, COMPANION_IDS, 0, now + 86_400 * 100_000)
        assert not mav.check_signature(bytearray(forged), *COMPANION_IDS)
        genuine = _signed_frame(key, COMPANION_IDS, 0, now + 20)
        assert not mav.check_signature(bytearray(genuine), *COMPANION_IDS), (
            "pymavlink now accepts the genuine frame after a forged one"
        )
    finally:
        receiver.close()


# -- key files -----------------------------------------------------------------------------------


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


GARBAGE = [
    ("missing", None, "cannot read"),
    ("short", b"ab" * 31, "64 hex characters"),
    ("not_hex", b"zz" * 32, "hex"),
    ("binary", os.urandom(32) + b"\xff", "64 hex characters"),
    ("all_zero", b"00" * 32, "all-zero"),
    ("empty", b"", "64 hex characters"),
]


@pytest.mark.parametrize("name,content,match", GARBAGE, ids=[g[0] for g in GARBAGE])
@pytest.mark.parametrize("cli", ["sitl", "companion", "companion_config"])
def test_key_file_garbage_is_one_line_and_exit_2(capsys, tmp_path, cli, name, content, match):
    path = tmp_path / f"{name}.key"
    if content is not None:
        path.write_bytes(content)
    if cli == "sitl":
        argv = ["sitl", "--mavlink", "udpin:127.0.0.1:9", "--sign-key", str(path)]
    elif cli == "companion":
        argv = ["companion", "--config", "demo", "--signing-key", str(path)]
    else:
        argv = ["companion", "--config", str(_config(tmp_path, path.name))]
    rc, out, err = _cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"wary {argv[0]}: error: signing key"), lines[0]
    assert match in lines[0] and str(path.name) in lines[0]


@pytest.mark.parametrize(
    "value,match",
    [("5", "expected a path string"), ('""', "expected a path string"),
     ('["a"]', "expected a path string")],
)  # fmt: skip
def test_config_signing_key_file_must_be_a_path(capsys, tmp_path, value, match):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'scenario = "{SCENARIO}"\n[mavlink]\nsigning_key_file = {value}\n')
    rc, _, err = _cli(capsys, "companion", "--config", str(cfg))
    assert rc == 2 and "signing_key_file" in err and match in err


def test_make_key_never_overwrites_and_companion_needs_a_config(capsys, tmp_path):
    key = tmp_path / "k"
    rc, _, err = _cli(capsys, "companion", "--make-key", str(key))
    assert rc == 0 and "mode 0600" in err  # a diagnostic (logging, stderr)
    first = key.read_text()
    assert len(first.strip()) == 64 and csigning.permission_warning(key) is None
    rc, _, err = _cli(capsys, "companion", "--make-key", str(key))
    assert rc == 2 and "already exists" in err and key.read_text() == first
    rc, _, err = _cli(capsys, "companion", "--make-key", str(tmp_path / "no" / "dir" / "k"))
    assert rc == 2 and "cannot create" in err
    rc, _, err = _cli(capsys, "companion")
    assert rc == 2 and "--config FILE is required" in err
    key.chmod(0o640)
    warning = csigning.permission_warning(key)
    assert warning is not None and "0640" in warning


# -- provisioning --------------------------------------------------------------------------------


@pytest.mark.network
def test_provision_key_on_a_vehicle_then_change_it_only_with_the_current_key(capsys, tmp_path):
    """``wary companion --provision-key`` sends SETUP_SIGNING and checks the vehicle then signs
    with the new key; once it signs, only a SETUP_SIGNING signed with its key changes it."""
    k1, k2 = tmp_path / "k1.key", tmp_path / "k2.key"
    csigning.make_key_file(k1)
    csigning.make_key_file(k2)
    rig = Rig(load_scenario(SCENARIO), tmp_path, signed=False)  # a vehicle without a key
    url = f"udpin:127.0.0.1:{rig.mav_port}"
    steps: list[tuple[int, str]] = []
    try:
        rig.start_sitl()  # no key: signing off
        # a signed companion link hears nothing from a vehicle that does not sign
        link = Link(LinkSettings(url=url, sign_key=csigning.load_key_file(k1)))
        hb = Heartbeat(link)
        try:
            assert wait_until(lambda: link.bad_signature > 5, 20.0)
            assert hb.info is None  # not one of them was taken for a heartbeat
            unsigned_dropped = link.bad_signature
        finally:
            hb.close()
            link.close()
        for argv in (
            ["--provision-key", str(k1)],  # accepted unsigned while the vehicle has no key
            ["--provision-key", str(k2)],  # unsigned, now refused: still k1
            ["--provision-key", str(k2), "--sign-key", str(k2)],  # signed with the wrong key
            ["--provision-key", str(k2), "--sign-key", str(k1)],  # signed with k1: changed
        ):
            rc, out, err = _cli(capsys, "companion", "--mavlink", url, "--provision-timeout",
                                "2", *argv)  # fmt: skip
            steps.append((rc, out.strip() + err.strip()))
        assert rig.sitl is not None
        rig.sitl.stop()
        counters = rig.sitl_counters()
    finally:
        rig.close()
    print("\n" + "\n".join(f"{rc}: {text}" for rc, text in steps), "\nSITL:", counters)
    assert unsigned_dropped > 5  # its heartbeats and telemetry, all unsigned
    assert steps[0][0] == 0 and "now signs with the key in" in steps[0][1]
    assert steps[1][0] == 1 and "did not take the key" in steps[1][1]
    assert steps[2][0] == 1 and "no autopilot heartbeat" in steps[2][1]
    assert steps[3][0] == 0 and "k2.key" in steps[3][1]
    assert counters["setup_signing_enable"] == 1 and counters["setup_signing_change"] == 1
    assert counters["signing_refused_by_type"]["SETUP_SIGNING"] == 1  # the unsigned attempt


def test_setup_signing_decisions():
    key, zero = bytes(range(1, 33)), bytes(32)
    act = ssigning.setup_signing_action
    assert act(False, False, key, 5) == "enable"
    assert act(False, False, zero, 0) == "ignored"
    assert act(True, False, key, 5) == "change"
    assert act(True, False, zero, 0) == "disable"
    assert act(True, True, zero, 0) == act(False, True, key, 5) == "refused_armed"
    with pytest.raises(ValueError, match="initial_timestamp"):
        act(False, False, key, -1)


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--provision-key", "K"], "needs --mavlink"),
        (["--provision-key", "K", "--mavlink", "serial:/dev/x"], "MAVLink URL"),
        (["--provision-key", "/nonexistent.key", "--mavlink", "udpin:127.0.0.1:9"], "cannot read"),
        (["--provision-key", "K", "--mavlink", "udpin:127.0.0.1:9", "--provision-timeout", "0"],
         "timeout"),
    ],
)  # fmt: skip
def test_provision_garbage_is_one_line_and_exit_2(capsys, tmp_path, argv, match):
    key = tmp_path / "K"
    csigning.make_key_file(key)
    argv = [str(key) if a == "K" else a for a in argv]
    rc, _, err = _cli(capsys, "companion", *argv)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and match in lines[0], err
