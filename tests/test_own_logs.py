"""wary reads its own outputs: the MCAP flight log (``companion/flightlog.py``) as a walk for
``wary predict --walk``, ``wary eval --walks`` (a file or a directory of them) and as a flight for
``wary calibrate --from-log``; and a damaged or foreign MCAP is one line naming the file.

The log is written by the real writers: the poses by the companion's real pose intake from
Zenoh on loopback (so the ``/poses`` records are the daemon's own), the setpoints, telemetry and
phase events through ``companion.flightlog.FlightLog`` in the daemon's shapes."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from calibration.errors import CalibrationError
from calibration.logfit import read_log
from companion.flightlog import FlightLog
from companion.grid import Room
from companion.intake import PoseIntake
from companion.messages import PoseMessage, ValidatorSettings, encode_pose, pose_key
from companion.zenoh_io import Publisher, ZenohSettings, open_session
from tests.netutil import free_port, wait_until
from tools.cli import main
from tools.walkio import WalkFormatError, load_walk, load_walks

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)  # the paper room
N_POSES = 30
DT_S = 0.1


def _ann_xy(k: int) -> tuple[float, float]:
    return -1.0 + 0.05 * k, 0.0  # east at 0.5 m/s


def _bob_xy(k: int) -> tuple[float, float]:
    return 0.5, -0.5 + 0.04 * k  # north at 0.4 m/s


@pytest.fixture(scope="module")
def pose_log(tmp_path_factory) -> Path:
    """A flight log whose /poses the real intake wrote: ann, then bob (0.05 s later)."""
    path = tmp_path_factory.mktemp("own") / "flight.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(ZenohSettings.listening(ep))
    sender = open_session(ZenohSettings.connecting(ep))
    log = FlightLog(path)
    intake = PoseIntake(daemon, ROOM, None, log,
                        ValidatorSettings(max_rate_hz=400.0, burst=100.0, max_time_offset_s=30.0,
                                          ahead_tol_s=30.0))  # fmt: skip
    pub = Publisher(sender)
    t0 = time.time()
    seen = 0

    def poll() -> bool:
        nonlocal seen
        intake.poll()
        seen = intake.validator.counters().get("accepted", 0)
        return seen >= 2 * N_POSES

    try:
        first = encode_pose(PoseMessage("ann", t0, 0, (*_ann_xy(0), 1.7)))

        def pump() -> bool:  # until the route exists, before the rest is sent
            pub.put(pose_key("ann"), first)
            return len(intake.queue) > 0

        assert wait_until(pump, 10.0, 0.05)
        for k in range(N_POSES):
            if k > 0:
                m = PoseMessage("ann", t0 + DT_S * k, k, (*_ann_xy(k), 1.7))
                pub.put(pose_key("ann"), encode_pose(m))
            m = PoseMessage("bob", t0 + 0.05 + DT_S * k, k, (*_bob_xy(k), 1.6))
            pub.put(pose_key("bob"), encode_pose(m))
        assert wait_until(poll, 10.0), f"intake accepted {seen} of {2 * N_POSES}"
    finally:
        intake.close()
        log.close()
        sender.close()
        daemon.close()
    return path


@pytest.mark.network
def test_walks_from_a_flight_log_every_person_in_order(pose_log):
    ann, bob = load_walks(pose_log)
    assert (ann.person_id, bob.person_id) == ("ann", "bob")
    assert len(ann) == len(bob) == N_POSES and ann.source == f"flightlog:{pose_log}"
    np.testing.assert_allclose(ann.t_s, DT_S * np.arange(N_POSES), atol=1e-6)
    np.testing.assert_allclose(bob.t_s, 0.05 + DT_S * np.arange(N_POSES), atol=1e-6)  # in step
    np.testing.assert_allclose(ann.xy_m, [_ann_xy(k) for k in range(N_POSES)], atol=1e-9)
    np.testing.assert_allclose(bob.xy_m[-1], _bob_xy(N_POSES - 1), atol=1e-9)
    assert ann.z_m is not None and np.allclose(ann.z_m, 1.7)
    assert ann.speeds_mps() == pytest.approx(np.full(N_POSES - 1, 0.5), rel=1e-4)


@pytest.mark.network
def test_predict_takes_the_first_person_says_so_and_person_chooses(pose_log, capsys, caplog):
    with caplog.at_level(logging.INFO, logger="tools.walkio"):
        assert load_walk(pose_log).person_id == "ann"  # not the longest (bob, by 0.05 s): first
    assert f"{pose_log} holds 2 people (ann, bob): using 'ann', the first seen; choose one " \
           "with --person" in caplog.text  # fmt: skip
    out_json = pose_log.parent / "predict.json"
    argv = ["predict", "--walk", str(pose_log), "--person", "bob", "--json", str(out_json)]
    assert main(argv) == 0
    assert f"walk 'bob' from flightlog:{pose_log}: 2.9 s" in capsys.readouterr().out
    rep = json.loads(out_json.read_text())
    assert len(rep["t"]) == N_POSES  # 2.9 s of walk at the predictor's 0.1 s


@pytest.mark.network
def test_eval_walks_a_directory_of_flight_logs(pose_log, tmp_path):
    walks = tmp_path / "logs"
    walks.mkdir()
    (walks / "a.mcap").write_bytes(pose_log.read_bytes())
    out = tmp_path / "out"
    argv = ["eval", "--walks", str(walks), "--methods", "infer", "--out", str(out), "--quiet"]
    assert main(argv) in (0, 1)  # 1: a violation in the study; both mean it read and flew
    rows = json.loads((out / "metrics.json").read_text())
    rows = rows["rows"] if isinstance(rows, dict) else rows
    assert [(r["walk"], r["method"]) for r in rows] == [("a.mcap", "infer")]


def _flight_log(path: Path, err_m: np.ndarray, flush_at: int | None = None) -> None:
    """Setpoints at 50 Hz along a line, telemetry = setpoint + err_m[k] just after each, 1.5 m
    off before 'phase ready' and after 'phase landing' (takeoff, landing: not tracking)."""
    t0_ns = 1_800_000_000_000_000_000
    with FlightLog(path, background_flush=False) as log:
        log.log("/events", {"text": "phase takeoff", "phase": "takeoff"}, t0_ns)
        n = err_m.shape[0]
        for k in range(-10, n + 10):
            t_ns = t0_ns + 1_000_000_000 + k * 20_000_000
            if k == 0:
                log.log("/events", {"text": "phase ready", "phase": "ready"}, t_ns - 1)
            if k == n:
                log.log("/events", {"text": "phase landing", "phase": "landing"}, t_ns - 1)
            sp = np.array([0.01 * k, 0.5, 1.5])
            off = err_m[k] if 0 <= k < n else np.array([0.0, 0.0, -1.5])
            log.log("/setpoint", {"p": sp, "v": [0.5, 0.0, 0.0], "plan": 1}, t_ns)
            log.log("/telemetry", {"p": sp + off, "v": [0.5, 0.0, 0.0], "time_boot_ms": k},
                    t_ns + 3_000_000)  # fmt: skip
            if flush_at is not None and k == flush_at:
                log.flush()  # a chunk ends here: a cut after it keeps what came before


def test_calibrate_from_a_flight_log(tmp_path, capsys):
    t = np.arange(200) * 0.02
    err = np.stack([0.05 * np.sin(3 * t), -0.08 * np.cos(2 * t), 0.02 * np.sin(t)], 1)
    path = tmp_path / "flight.mcap"
    _flight_log(path, err)
    est = read_log(path)
    assert est.samples == 200 and est.frame == "room ENU"  # not the takeoff nor the landing
    np.testing.assert_allclose(est.max_abs_m, np.abs(err).max(axis=0), atol=1e-6)
    js = tmp_path / "e.json"
    assert main(["calibrate", "--from-log", str(path), "--json", str(js)]) == 0
    assert "/telemetry against /setpoint): 200 samples over 4.0 s" in capsys.readouterr().out
    assert json.loads(js.read_text())["estimate_m"][1] == pytest.approx(1.25 * 0.08, rel=1e-3)


def test_calibrate_reads_a_cut_log_to_its_last_chunk(tmp_path, caplog):
    err = np.full((200, 3), 0.03)
    err[150:] = 0.09  # after the cut: not read
    path = tmp_path / "flight.mcap"
    _flight_log(path, err, flush_at=120)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with caplog.at_level(logging.WARNING, logger="calibration.logfit"):
        est = read_log(cut)
    assert est.samples == 121 and np.allclose(est.max_abs_m, 0.03, atol=1e-6)
    assert f"{cut}: cut short" in caplog.text


def _foreign_mcap(path: Path) -> None:
    """A finished MCAP from the mcap package's own writer, with no wary channel in it."""
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone else")
        sid = w.register_schema("Chat", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/chatter", "json", sid)
        w.add_message(cid, log_time=1, data=b'{"text": "hi"}', publish_time=1)
        w.finish()


def test_garbage_mcap_is_one_line_naming_the_file(tmp_path, capsys):
    err = np.full((50, 3), 0.01)
    good = tmp_path / "good.mcap"
    _flight_log(good, err)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[:300])
    foreign = tmp_path / "foreign.mcap"
    _foreign_mcap(foreign)
    with pytest.raises(WalkFormatError, match=rf"^{truncated}: truncated MCAP \(.+\) with no "
                       r"complete /poses messages before the cut; channels: "):  # fmt: skip
        load_walks(truncated)
    with pytest.raises(WalkFormatError, match=rf"^{foreign}: no /poses channel in this MCAP "
                       r"\(not a wary flight log\?\); channels: /chatter$"):  # fmt: skip
        load_walks(foreign)
    with pytest.raises(WalkFormatError, match=rf"^{good}: channel /poses has no messages$"):
        load_walks(good)
    with pytest.raises(CalibrationError, match=rf"^{truncated}: truncated MCAP \(.+\); no "):
        read_log(truncated)
    with pytest.raises(CalibrationError, match=rf"^{foreign}: no /telemetry or /setpoint "
                       "positions .* channels: /chatter$"):  # fmt: skip
        read_log(foreign)
    for argv in (["predict", "--walk", str(foreign)], ["calibrate", "--from-log", str(truncated)],
                 ["eval", "--walk", str(truncated), "--quiet"]):  # fmt: skip
        assert main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and argv[2] in lines[0], lines
