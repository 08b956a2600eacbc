"""Crash and restart over real processes on 127.0.0.1 (docs/crash-restart.md).

- ``wary companion`` SIGKILLed mid-flight: the SITL's offboard-loss failsafe holds (seen by an
  independent pymavlink client of the SITL), the flight log up to the last second is readable and
  recoverable; a restarted daemon takes the vehicle over in hold (no disarm, no second takeoff,
  from where it is) and finishes the mission within the SITL's hold time, before its failsafe
  would land.
- a link outage with the vehicle in the air (the SITL frozen with SIGSTOP): the daemon stops
  streaming, waits, and resumes the mission from where the vehicle holds (the default,
  ``resume_offboard_after_regain = true``).

The SITL listens (``udpin``) and answers every client, so the observer and the companions (each
``udpout``, a restarted one from a new port) all see its telemetry.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_config
from companion.flightlog import read_log, recover_log
from companion.scenario import load_scenario
from tests.gcs_observer import GcsObserver
from tests.mavpeer import AutopilotPeer
from tests.netutil import free_port, wait_until
from tools.demo import Rig, demo_walk, with_standing_tail
from tools.walkio import save_walk_csv

pytestmark = [pytest.mark.network, pytest.mark.slow]

# the SITL's hold after offboard loss before it lands (PX4: COM_FAIL_ACT_T); a restart must come
# within it.  The daemon's start-up on this loaded 2-core machine: 6-19 s (docs/crash-restart.md)
SITL_HOLD_S = 25.0  # PX4's largest COM_FAIL_ACT_T
OFFBOARD_LOSS_S = 1.0  # the SITL's COM_OF_LOSS_T (default)
# the daemon's link-loss timeout in the shipped config the tests run (3 s: three missed 1 Hz
# heartbeats, companion.mavlink.heartbeat)
HEARTBEAT_TIMEOUT_S = load_config("demo").mavlink.heartbeat_timeout_s


def _rig(tmp_path: Path, tail_s: float) -> tuple[Rig, Path, int]:
    sc = load_scenario("demo-crossing")
    rig = Rig(sc, tmp_path)
    walk_csv = tmp_path / "walk.csv"
    save_walk_csv(walk_csv, with_standing_tail(demo_walk(sc), tail_s))
    port = free_port(socket.SOCK_DGRAM)
    return rig, walk_csv, port


def _start(rig: Rig, port: int, *sitl_extra: str) -> None:
    # the suite's launchers; the later --mavlink wins: the SITL listens, the companion sends
    rig.start_sitl("--mavlink", f"udpin:127.0.0.1:{port}", *sitl_extra)
    rig.start_companion("--mavlink", f"udpout:127.0.0.1:{port}")


def _texts(log_path: Path) -> list[str]:
    return [r.data.get("text", "") for r in read_log(log_path) if r.topic == "/events"]


def test_daemon_sigkilled_holds_log_recovers_restart_takes_over_survives_outage_finishes(
    tmp_path,
):
    """One flight, three faults in turn (one flight keeps the suite short): the daemon SIGKILLed,
    a restarted daemon, then a link outage under the restarted daemon."""
    rig, walk_csv, port = _rig(tmp_path, tail_s=80.0)
    obs = GcsObserver(port, system_id=250)
    sc = rig.scenario
    goal = np.asarray(sc.robot_goal_m)
    first_log = rig.log_path  # (the restarted daemon writes the same path)
    try:
        _start(rig, port, "--failsafe-land-after", str(SITL_HOLD_S))
        assert rig.wait_phase("waiting_person", 240.0), rig.companion.lines
        rig.start_bridge(walk_csv)
        assert rig.wait_phase("mission", 30.0), rig.companion.lines
        time.sleep(2.5)  # on its way round her
        # -- 1. SIGKILL: no landing, no log footer, no goodbye
        first = rig.companion
        first.kill()
        kill_s = time.time()
        first.stop()  # (closes the launcher's files; the process is gone)
        at_kill = obs.last_position()
        # the SITL's failsafe: offboard setpoints lost for COM_OF_LOSS_T -> hold where it is
        assert wait_until(lambda: obs.last().mode == "LOITER", 5.0), obs.last()
        hold_s = time.time()
        size_at_kill = first_log.stat().st_size
        # -- 2. the same command again at once (the same log path: the killed daemon's log is
        # kept); its start-up takes seconds, during which the SITL holds on its own
        restart_s = time.time()
        rig.start_companion("--mavlink", f"udpout:127.0.0.1:{port}")
        kept = rig.companion.wait_line(lambda s: "was unfinished" in s, 60.0)
        assert kept is not None, rig.companion.lines
        assert rig.wait_phase("mission", 60.0), rig.companion.lines
        took_over_s = time.time()
        time.sleep(2.0)
        # -- 3. a link outage in the air: the SITL frozen (SIGSTOP), the vehicle stays up
        assert rig.sitl is not None
        rig.sitl.proc.send_signal(signal.SIGSTOP)
        stop_s = time.time()
        assert rig.wait_phase("link_lost", HEARTBEAT_TIMEOUT_S + 7.0), rig.companion.lines
        time.sleep(1.0)
        rig.sitl.proc.send_signal(signal.SIGCONT)
        cont_s = time.time()
        assert rig.wait_phase("resuming", 15.0), rig.companion.lines[-10:]
        rc = rig.companion.wait(90.0)
        end_s = time.time()
        assert rc == 0, rig.companion.lines[-20:]
    finally:
        if rig.sitl is not None and rig.sitl.alive():
            rig.sitl.proc.send_signal(signal.SIGCONT)
        rig.close()
        obs.close()
    summary = rig.companion_summary()
    recs2 = list(read_log(rig.log_path))
    ev = [(r.log_time_ns * 1e-9, r.data.get("text", "")) for r in recs2 if r.topic == "/events"]
    lost_s = next(t for t, e in ev if e == "autopilot heartbeat lost")
    back_s = next(t for t, e in ev if e == "autopilot heartbeat regained")
    offboard_s = next(s.t_wall_s for s in obs.between(restart_s) if s.mode == "OFFBOARD")
    held = obs.positions(hold_s, min(hold_s + 2.0, offboard_s - 0.1))  # the SITL's own hold
    assert len(held) > 20
    print(f"\nkill -> hold {hold_s - kill_s:.2f} s; restart {restart_s - kill_s:.2f} s after "
          f"the kill; offboard again {offboard_s - restart_s:.2f} s, mission "
          f"{took_over_s - restart_s:.2f} s after the restart; outage {cont_s - stop_s:.2f} s "
          f"(lost {lost_s - stop_s:.2f} s after the freeze); "
          f"reached {summary.get('reached_goal')}; "
          f"losses {summary.get('heartbeat_losses')}")  # fmt: skip

    # -- 1. the hold: armed, in the air, within reach of where it was
    assert at_kill.armed and at_kill.pos_enu_m is not None and at_kill.pos_enu_m[2] > 1.0
    p_kill = np.asarray(at_kill.pos_enu_m)
    # it coasts on the last position+velocity setpoint for COM_OF_LOSS_T, then brakes
    drift_m = np.linalg.norm(held - p_kill, axis=1).max()
    assert drift_m <= sc.robot_speed_mps * (OFFBOARD_LOSS_S + 1.0), drift_m
    # once held, it stays put (tracking error within the calibrated bound, a few cm)
    assert np.ptp(held, axis=0).max() < 0.1, np.ptp(held, axis=0)
    # the killed daemon's log: the mcap package's readers refuse it; read_log and recover_log
    # read every complete chunk, up to the last second
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    cut = Path(kept.rsplit("kept as ", 1)[1])
    assert cut.parent == tmp_path and cut.stat().st_size == size_at_kill
    kill_ns = int(kill_s * 1e9)
    for readers in (make_reader, NonSeekingReader):  # the mcap package refuses the cut tail
        with open(cut, "rb") as f, pytest.raises(McapError):
            sum(1 for _ in readers(f).iter_messages())
    recs = list(read_log(cut))
    assert recs and (kill_ns - max(r.log_time_ns for r in recs)) * 1e-9 <= 1.5
    assert {"/telemetry", "/setpoint", "/plan", "/poses"} <= {r.topic for r in recs}
    fixed = tmp_path / "killed-recovered.mcap"
    info = recover_log(cut, fixed)
    assert not info.was_finished and info.messages == len(recs)
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(recs)
        assert sum(1 for _ in reader.iter_messages()) == len(recs)

    # -- 2. the restart took over in hold: never disarmed, no second takeoff, from where it was
    texts = [e for _, e in ev]
    assert any(t.startswith("vehicle already flying") for t in texts), texts
    assert "phase takeoff" not in texts and "phase arming" not in texts
    # the fresh core saw the people as they are now before the mission went on
    first_pose_s = next(r.log_time_ns * 1e-9 for r in recs2 if r.topic == "/poses")
    mission_s = next(t for t, e in ev if e == "phase mission")
    assert first_pose_s <= mission_s
    # until the restarted daemon's own landing (after the goal): never LAND, never disarmed
    landing_at = next(t for t, e in ev if e == "phase landing")
    assert next(t for t, e in ev if e.startswith("goal reached")) < landing_at
    flying = obs.between(kill_s, landing_at - 0.2)
    assert not [s for s in flying if s.mode == "LAND"]  # the failsafe never began its landing
    assert all(s.armed for s in flying)
    z = np.asarray([s.pos_enu_m[2] for s in flying if s.pos_enu_m])
    assert z.min() > 1.0, z.min()  # no descent, no re-climb from the floor
    assert "OFFBOARD" in {s.mode for s in obs.between(restart_s, stop_s)}
    sp0 = next(r for r in recs2 if r.topic == "/setpoint")  # its first setpoint: the hold point
    assert np.linalg.norm(np.asarray(sp0.data["p"]) - held[-1]) < 0.1

    # -- 3. the outage: the loss declared heartbeat_timeout_s after the SITL's last heartbeat
    # (1 Hz: 0-1 s before the freeze; checked every 0.1 s), streaming stopped while the autopilot
    # was silent, then the mission resumed
    lost_after_s = lost_s - stop_s
    assert HEARTBEAT_TIMEOUT_S - 1.1 <= lost_after_s <= HEARTBEAT_TIMEOUT_S + 1.0, lost_after_s
    sp_t = np.asarray([r.log_time_ns * 1e-9 for r in recs2 if r.topic == "/setpoint"])
    assert not np.any((sp_t > lost_s + 0.1) & (sp_t < back_s))
    assert np.sum(sp_t > back_s) > 100
    assert summary["heartbeat_losses"] == 1
    after = texts[texts.index("phase resuming") :]
    assert "phase takeoff" not in after and "phase arming" not in after
    modes_after = [s.mode for s in obs.between(cont_s)]
    assert "LOITER" in modes_after and "OFFBOARD" in modes_after[modes_after.index("LOITER") :]

    # -- and the mission finished: the goal reached (independent telemetry), then landed
    assert summary["reached_goal"] is True
    pos = obs.positions(cont_s, end_s)
    assert np.linalg.norm(pos - goal, axis=1).min() <= 0.1
    assert pos[-1, 2] < 0.1


def _touch_down(peer: AutopilotPeer) -> threading.Event:
    """When the peer reports the ground (after LAND), put its position there too; set the
    returned event to stop."""
    done = threading.Event()

    def run() -> None:
        while not done.wait(0.05):
            with peer.lock:
                if peer.landed == 1:
                    peer.pos_ned = [peer.pos_ned[0], peer.pos_ned[1], 0.0]

    threading.Thread(target=run, daemon=True).start()
    return done


def test_restart_finds_the_vehicle_landing_by_its_failsafe_and_leaves_it_to_land(tmp_path):
    """Restarted too late (the failsafe's hold is over, the vehicle is landing): no take-over,
    no arming, no climb; one clear error, exit status 1."""
    port = free_port(socket.SOCK_DGRAM)
    peer = AutopilotPeer(f"udpout:127.0.0.1:{port}")
    with peer.lock:  # armed, in the air, PX4 AUTO.LAND
        peer.armed, peer.custom_mode = True, 0x06040000
        peer.landed, peer.pos_ned = 4, [0.8, -1.5, -1.2]  # MAV_LANDED_STATE_LANDING
    done = _touch_down(peer)
    try:
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "companion", "--config", "demo", "--mavlink",
             f"udpin:127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{free_port()}", "--log",
             str(tmp_path / "late.mcap"), "--allow-unsigned"],
            capture_output=True, text=True, env=env, timeout=90.0,
        )  # fmt: skip
    finally:
        done.set()
        peer.close()
    assert r.returncode == 1, r.stdout + r.stderr
    assert "the vehicle is landing (its failsafe acted): not taking over" in r.stdout
    cmds = [c.msg for c in peer.commands]
    assert not any(c.command == 400 and c.param1 == 1.0 for c in cmds)  # never armed
    assert not any(c.command == 176 and int(c.param2) == 6 for c in cmds)  # no offboard
    assert not peer.setpoints  # nothing streamed


def test_link_blip_at_the_goal_is_recovered_and_streaming_goes_on(tmp_path):
    """At the goal with ``land = false`` (phase at_goal) the main thread only waited for a stop:
    a heartbeat blip paused the streamer for good and the autopilot's failsafe landed the drone
    (found by the soak).  Now every loss is recovered.  A pymavlink autopilot peer already in the
    air (so the daemon takes it over, the restart path) flies the setpoints it gets."""
    from companion.config import CONFIG_DIR

    cfg = tmp_path / "at-goal.toml"
    text = (CONFIG_DIR / "demo.toml").read_text()
    text = text.replace("land = true", "land = false").replace(
        "[flight]\n", "[flight]\ngoal = [-1.2, 0.8, 1.5]\n"
    )
    cfg.write_text(text)
    port = free_port(socket.SOCK_DGRAM)
    peer = AutopilotPeer(f"udpout:127.0.0.1:{port}")
    with peer.lock:  # armed, in the air at the scenario's start, PX4 AUTO.LOITER
        peer.armed, peer.custom_mode = True, 0x03040000
        peer.landed, peer.pos_ned = 2, [0.8, -1.5, -1.5]
    done = _touch_down(peer)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "companion", "--config", str(cfg), "--mavlink",
         f"udpin:127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{free_port()}", "--log",
         str(tmp_path / "blip.mcap"), "--wait-for-person", "0", "--allow-unsigned"],
        stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert wait_until(lambda: "wary companion: phase at_goal" in lines, 90.0), lines
        peer.beating = False  # the autopilot goes silent: the heartbeat timeout, then 1 s more
        quiet_s = time.monotonic()
        assert wait_until(
            lambda: "wary companion: phase link_lost" in lines, HEARTBEAT_TIMEOUT_S + 5.0
        ), lines
        lost_after_s = time.monotonic() - quiet_s
        time.sleep(1.0)
        silent_s = time.monotonic()
        peer.beating = True
        assert wait_until(lambda: "wary companion: phase resuming" in lines, 10.0), lines
        assert wait_until(lambda: lines.count("wary companion: phase at_goal") == 2, 30.0), lines
        time.sleep(1.0)
        with peer.lock:
            recent = [s for s in peer.setpoints if s.rx_s > time.monotonic() - 1.0]
            paused = [s for s in peer.setpoints if silent_s - 0.8 < s.rx_s < silent_s]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(40.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        done.set()
        peer.close()
        reader.join(timeout=5.0)
    # the peer beats at 5 Hz: lost within 0.2 s + the timeout (+ the 0.1 s check, the pipe)
    print(f"\nsilent -> link_lost {lost_after_s:.2f} s (timeout {HEARTBEAT_TIMEOUT_S:g} s)")
    assert HEARTBEAT_TIMEOUT_S - 0.3 <= lost_after_s <= HEARTBEAT_TIMEOUT_S + 1.5, lost_after_s
    assert len(recent) > 30  # streaming again at ~50 Hz, at the goal
    assert not paused  # nothing was streamed while the autopilot was silent
    assert np.allclose([recent[-1].msg.x, recent[-1].msg.y, recent[-1].msg.z], [0.8, -1.2, -1.5],
                       atol=0.1)  # fmt: skip
    assert any(t.startswith("wary companion: vehicle already flying") for t in lines)
