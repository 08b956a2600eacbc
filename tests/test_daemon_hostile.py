"""Hostile peers on the MAVLink side of a real flight (issue 14, finding 3): ``wary sitl`` and
``wary companion`` as processes on 127.0.0.1, attackers and a second ground station as pymavlink
peers beside them.  Two flights (about 35 s each):

- The demo's link is signed (``tools.demo.Rig`` writes a 0600 key for both sides): an unsigned
  injector's COMMAND_LONG (forced disarm, DO_SET_MODE land) is refused by the vehicle.  Then a
  ground station *with* the key (another operator, a pilot) switches it to hold: the companion
  says so within about a heartbeat, stops its mission (phase ``overridden``, in its log and its
  published state) and never takes it back; the station then disarms it, and it is never re-armed.
- On an unsigned link (explicitly ``--allow-unsigned``), a spoofed LOCAL_POSITION_NED from another
  UDP port is refused and counted, the mission goes on (it used to land), and the spoofer hears
  nothing from the companion.  Then an autopilot failsafe the companion did not command (offboard
  loss while it was frozen) stops the mission the same way; the autopilot lands by itself.

(The disarm as the first foreign act, and the plain mode/failsafe classification: the pure tests
in tests/test_authority.py.)
"""

from __future__ import annotations

import math
import signal
import socket
import stat
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.flightlog import read_log
from companion.mavlink import signing as csigning
from companion.scenario import load_scenario
from frames import enu_to_ned
from sitl.mavlink_endpoint import mavutil_v2
from sitl.px4_modes import MAIN_AUTO, SUB_AUTO_LAND, SUB_AUTO_LOITER, FlightMode
from tests.gcs_observer import GcsObserver
from tests.netutil import free_port
from tools.demo import Rig

pytestmark = [pytest.mark.network, pytest.mark.slow]

SCENARIO = "demo-crossing"
ALT_M = 0.8
GOAL_ENU_M = (-0.3, 0.8, ALT_M)  # 1.2 m east of the start: a short mission
ARM_DISARM, DO_SET_MODE, FORCE = 400, 176, 21196.0
NAN = math.nan


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "short.toml"
    cfg.write_text(
        f'drone_id = "d0"\nscenario = "{SCENARIO}"\n[mavlink]\nsigning = "required"\n'
        f"[flight]\ngoal = {list(GOAL_ENU_M)}\ntakeoff_alt_m = {ALT_M}\nwait_for_person_s = 0.0\n"
        "hold_at_goal_s = 0.5\n"
    )
    return cfg


def _start(rig: Rig) -> int:
    """SITL listening (so that peers can reach it), companion sending to it; returns the port."""
    port = free_port(socket.SOCK_DGRAM)
    rig.start_sitl("--mavlink", f"udpin:127.0.0.1:{port}")
    rig.start_companion("--mavlink", f"udpout:127.0.0.1:{port}")
    return port


def _gcs(port: int, key: bytes | None, system_id: int = 255) -> Any:
    conn = mavutil_v2().mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id,
                                           source_component=190)  # fmt: skip
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn


def _foreign_command(conn: Any, act: str) -> None:
    if act == "disarm":
        conn.mav.command_long_send(1, 1, ARM_DISARM, 0, 0.0, FORCE, NAN, NAN, NAN, NAN, NAN)
    else:  # DO_SET_MODE AUTO.LOITER (hold)
        conn.mav.command_long_send(1, 1, DO_SET_MODE, 0, 1.0, float(MAIN_AUTO),
                                   float(SUB_AUTO_LOITER), NAN, NAN, NAN, NAN)  # fmt: skip


def _unsigned_injection(port: int) -> int:
    """Forced disarms and DO_SET_MODE land from a process without the key; how many sent."""
    conn = _gcs(port, None, system_id=254)
    try:
        for _ in range(3):
            conn.mav.command_long_send(1, 1, ARM_DISARM, 0, 0.0, FORCE, NAN, NAN, NAN, NAN, NAN)
            conn.mav.command_long_send(1, 1, DO_SET_MODE, 0, 1.0, float(MAIN_AUTO),
                                       float(SUB_AUTO_LAND), NAN, NAN, NAN, NAN)  # fmt: skip
            time.sleep(0.05)
    finally:
        conn.close()
    return 6


def _states(log_path: Path) -> list[tuple[float, dict]]:
    return [(r.log_time_ns * 1e-9, r.data) for r in read_log(log_path) if r.topic == "/state"]


def test_a_foreign_mode_change_stops_the_mission_and_a_foreign_disarm_is_never_undone(tmp_path):
    rig = Rig(load_scenario(SCENARIO), tmp_path, config=str(_config(tmp_path)))
    assert rig.key_file is not None  # the demo's rig signs by default, with a 0600 key
    assert stat.S_IMODE(rig.key_file.stat().st_mode) == 0o600
    key = csigning.load_key_file(rig.key_file)
    seen: dict[str, Any] = {}
    observer = keyed = None
    try:
        port = _start(rig)
        observer = GcsObserver(port, system_id=250)  # unsigned: it only watches
        assert rig.wait_phase("mission", 120.0), rig.companion.lines  # type: ignore[union-attr]
        time.sleep(1.0)
        t_inject = time.time()
        seen["unsigned_sent"] = _unsigned_injection(port)
        time.sleep(1.5)
        seen["after_injection"] = observer.heartbeats(t_inject, time.time())
        keyed = _gcs(port, key)  # another ground station, with the key
        seen["t_mode"] = time.time()
        _foreign_command(keyed, "mode")
        seen["line"] = rig.companion.wait_line(  # type: ignore[union-attr]
            lambda s: "phase overridden" in s, 5.0
        )
        seen["t_said"] = time.time()
        time.sleep(3.0)  # the companion must not take the vehicle back meanwhile
        seen["t_disarm"] = time.time()
        _foreign_command(keyed, "disarm")
        time.sleep(4.0)  # ... nor re-arm it
        seen["alive"] = rig.companion.alive()  # type: ignore[union-attr]
        rig.companion.signal(signal.SIGTERM)  # type: ignore[union-attr]
        seen["exit"] = rig.companion.wait(30.0)  # type: ignore[union-attr]
        time.sleep(1.0)
        rig.sitl.stop()  # type: ignore[union-attr]
        counters = rig.sitl_counters()
    finally:
        for c in (observer, keyed):
            if c is not None:
                c.close()
        rig.close()
    summary = rig.companion_summary()
    held = observer.heartbeats(seen["t_mode"] + 1.0, seen["t_disarm"])
    after = observer.heartbeats(seen["t_disarm"] + 1.0)
    print(f"\nmode change: said {seen['t_said'] - seen['t_mode']:.2f} s after the command: "
          f"{seen['line']!r}; SITL refused {counters.get('signing_refused_by_type')}; "
          f"override {summary.get('override')!r}")  # fmt: skip
    # the unsigned injector was refused: still armed and in offboard through it
    assert counters["signing_refused_by_type"]["COMMAND_LONG"] == seen["unsigned_sent"]
    inj = seen["after_injection"]
    assert len(inj) >= 1 and all(h.armed and h.custom_mode == FlightMode.OFFBOARD.custom_mode
                                 for h in inj)  # fmt: skip
    # the keyed mode change was obeyed; the companion said so within a heartbeat (1 Hz)
    assert seen["line"] is not None, rig.companion.lines  # type: ignore[union-attr]
    assert seen["t_said"] - seen["t_mode"] < 3.0
    assert seen["alive"] and seen["exit"] == 1
    want = "mode changed to hold (commanded: offboard)"
    assert want in summary["override"] and summary["phase"] == "overridden"
    assert any(want in e for e in rig.companion.lines)  # type: ignore[union-attr]
    st = [d for t, d in _states(rig.log_path) if t > seen["t_said"] + 0.5]
    assert st and all(d["phase"] == "overridden" and want in d["override"] for d in st)
    assert not summary["reached_goal"]
    # never undone: held where the other station put it, then never re-armed after its disarm
    assert len(held) >= 2 and all(h.armed and h.custom_mode == FlightMode.HOLD.custom_mode
                                  for h in held)  # fmt: skip
    assert len(after) >= 4 and not any(h.armed for h in after)


SPOOF_ENU_M = (-1.0, 0.8, 0.2)  # 0.6 m below the reference: far beyond 3 x E in z


def _spoof(port: int, duration_s: float) -> tuple[int, int]:
    """LOCAL_POSITION_NED (and autopilot heartbeats) as system 1 from another port; returns
    (frames sent, datagrams the spoofer received meanwhile)."""
    conn = mavutil_v2().mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                           source_component=1)  # fmt: skip
    n_ned = [float(v) for v in enu_to_ned(SPOOF_ENU_M)]
    sent = heard = 0
    conn.port.settimeout(0.0)
    t_end = time.monotonic() + duration_s
    try:
        k = 0
        while time.monotonic() < t_end:
            if k % 25 == 0:
                conn.mav.heartbeat_send(2, 12, 0x81, 6 << 16, 4)
                sent += 1
            conn.mav.local_position_ned_send(10**8 + 20 * k, *n_ned, 0.0, 0.0, 0.0)
            sent += 1
            k += 1
            try:
                while conn.port.recvfrom(65535):
                    heard += 1
            except OSError:
                pass
            time.sleep(0.02)
    finally:
        conn.close()
    return sent, heard


def test_a_spoofed_position_is_refused_and_an_autopilot_failsafe_stops_the_mission(tmp_path):
    """Unsigned on purpose (``--allow-unsigned``), so that only the peer lock stands between the
    spoofer and the pipeline.  Then the companion is frozen for 1.8 s (SIGSTOP; its heartbeat
    timeout is 3 s, so the link is not lost) and misses the autopilot's offboard-loss timeout
    (1 s): the SITL's failsafe holds, then lands.  Running again, the companion finds the failsafe
    on the next heartbeat, stops its mission and leaves the landing to the autopilot."""
    rig = Rig(load_scenario(SCENARIO), tmp_path, config=str(_config(tmp_path)), signed=False)
    seen: dict[str, Any] = {}
    try:
        port = free_port(socket.SOCK_DGRAM)
        rig.start_sitl("--mavlink", f"udpout:127.0.0.1:{port}")  # the companion listens: udpin
        rig.start_companion("--mavlink", f"udpin:127.0.0.1:{port}")
        assert rig.wait_phase("mission", 120.0), rig.companion.lines  # type: ignore[union-attr]
        seen["t0"] = time.time()
        seen["sent"], seen["heard"] = _spoof(port, 2.0)
        seen["t1"] = time.time()
        time.sleep(1.0)  # a landing for the spoofed error would have begun by now (it did)
        seen["lines_after_spoof"] = list(rig.companion.lines)  # type: ignore[union-attr]
        rig.companion.proc.send_signal(signal.SIGSTOP)  # type: ignore[union-attr]
        time.sleep(1.8)
        rig.companion.proc.send_signal(signal.SIGCONT)  # type: ignore[union-attr]
        seen["t_cont"] = time.time()
        seen["line"] = rig.companion.wait_line(  # type: ignore[union-attr]
            lambda s: "failsafe changed the mode" in s, 5.0
        )
        seen["t_said"] = time.time()
        time.sleep(7.0)  # the SITL's failsafe lands after 5 s of hold; nobody takes it back
        rig.companion.signal(signal.SIGTERM)  # type: ignore[union-attr]
        seen["exit"] = rig.companion.wait(30.0)  # type: ignore[union-attr]
        rig.sitl.stop()  # type: ignore[union-attr]
        counters = rig.sitl_counters()
    finally:
        rig.close()
    summary = rig.companion_summary()
    err = (tmp_path / "companion.stderr").read_text()
    print(f"\nspoofer sent {seen['sent']} frames, heard {seen['heard']} datagrams; refused "
          f"{summary.get('mavlink_refused')}; failsafe said {seen['t_said'] - seen['t_cont']:.2f} "
          f"s after SIGCONT: {seen['line']!r}")  # fmt: skip
    # the spoof: refused, counted, logged; no landing; the spoofer heard nothing from us
    lines = seen["lines_after_spoof"]
    assert not any("wind_descent" in s or "guarantee lost" in s for s in lines), lines
    assert lines[-1] == "wary companion: phase mission", lines
    assert seen["heard"] == 0  # the companion's stream went to the SITL only
    assert summary["mavlink_refused"]["foreign_address"] == seen["sent"]
    assert "refused frames from 127.0.0.1" in err and "foreign address" in err
    assert "MAVLink unsigned" in "\n".join(lines) and "--allow-unsigned" in err
    recs = list(read_log(rig.log_path))
    tel = [np.asarray(r.data["p"]) for r in recs if r.topic == "/telemetry"
           and seen["t0"] <= r.log_time_ns * 1e-9 <= seen["t1"]]  # fmt: skip
    assert len(tel) > 50 and min(abs(p[2] - SPOOF_ENU_M[2]) for p in tel) > 0.3
    # the failsafe: the SITL acted, the companion said so and stopped; never offboard again
    assert counters.get("offboard_loss", 0) >= 1
    assert seen["line"] is not None and seen["t_said"] - seen["t_cont"] < 3.0
    assert summary["phase"] == "overridden" and seen["exit"] == 1
    assert summary["heartbeat_losses"] == 0 and not summary["reached_goal"]
    modes = [r.data["mode"] for r in recs if r.topic == "/state"
             and r.log_time_ns * 1e-9 > seen["t_said"] + 1.5]  # fmt: skip
    assert len(modes) > 10 and "offboard" not in modes and modes[-1] == "land", modes
