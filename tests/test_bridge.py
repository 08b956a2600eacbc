"""The mocap bridge: pure schedule/transform pieces, and the real bridge publishing over Zenoh."""

from __future__ import annotations

import io
import logging
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion.grid import Room
from companion.messages import PoseMessage, PoseValidator, decode_pose
from companion.zenoh_io import ReceiveQueue, Subscriber, ZenohSettings, open_session
from tests.netutil import free_port, wait_until
from tools.bridge_cli import (
    Progress,
    build_schedule,
    loop_start_offset_s,
    progress_line,
    stamp_s,
)
from tools.cli import main as wary_main
from tools.mocap_live import (
    MocapConfig,
    RoomTransform,
    load_mocap_config,
    matrix_to_quat,
    parse_body_map,
    quat_to_matrix,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
PAPER_ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)


def walk(pid, t, xy, z=None):
    return SimpleNamespace(
        person_id=pid, t_s=np.asarray(t, float), xy_m=np.asarray(xy, float), z_m=z
    )


# -- pure ----------------------------------------------------------------------------------------


def test_schedule_merges_people_in_time_and_skips_repeated_times():
    a = walk("a", [0.0, 0.2, 0.2, 0.4], [[0, 0], [1, 0], [9, 9], [2, 0]])
    b = walk("b", [0.1, 0.3], [[5, 5], [6, 6]], z=np.array([1.0, 1.1]))
    s = build_schedule([a, b], default_z_m=1.7)
    assert s.person == ("a", "b", "a", "b", "a")
    np.testing.assert_allclose(s.offset_s, [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(s.p_room_m[:, 2], [1.7, 1.0, 1.7, 1.1, 1.7])
    np.testing.assert_allclose(s.p_room_m[2], [1.0, 0.0, 1.7])  # the first of the equal times
    assert s.skipped_same_time == 1
    assert s.period_s == pytest.approx(0.2)
    assert s.span_s == pytest.approx(0.4)


def test_stamps_and_loops():
    s = build_schedule([walk("a", [10.0, 10.5, 11.0], [[0, 0]] * 3)], 1.7)
    assert stamp_s(1000.0, 0.5, rate=2.0) == 1000.25
    assert loop_start_offset_s(s, 0) == 0.0
    assert loop_start_offset_s(s, 2) == pytest.approx(2 * (1.0 + 0.5))
    line = progress_line(3, 10, 1.0, 4.0, 1, 2, 2.0)
    assert "3/10 poses" in line and "loop 2" in line and "x2" in line


def test_schedule_refuses_nothing_and_bad_z():
    with pytest.raises(ValueError, match="no walks"):
        build_schedule([], 1.7)
    with pytest.raises(ValueError, match="--z"):
        build_schedule([walk("a", [0.0], [[0, 0]])], float("nan"))


def test_yup_to_enu_yaw_and_offset():
    yup = RoomTransform(up_axis="y")
    np.testing.assert_allclose(yup.position([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])  # y up -> z up
    assert np.linalg.det(yup.rotation) == pytest.approx(1.0)  # a rotation, not a reflection
    t = RoomTransform(up_axis="z", yaw_deg=90.0, offset_m=(0.5, -1.0, 0.0))
    np.testing.assert_allclose(t.position([1.0, 0.0, 1.7]), [0.5, 0.0, 1.7], atol=1e-12)
    np.testing.assert_allclose(t.position(np.zeros((4, 3))), [[0.5, -1.0, 0.0]] * 4)
    with pytest.raises(ValueError, match="3-vectors"):
        t.position([1.0, 2.0])


def test_orientation_transform():
    yup = RoomTransform(up_axis="y")
    np.testing.assert_allclose(yup.orientation([1.0, 0, 0, 0]), [1.0, 0, 0, 0], atol=1e-12)
    # a body turned 90 deg about the mocap's up axis (y) is turned 90 deg about the room's z
    h = math.sqrt(0.5)
    q_room = yup.orientation([h, 0.0, h, 0.0])
    np.testing.assert_allclose(q_room, [h, 0.0, 0.0, h], atol=1e-12)
    # with yaw, a body aligned with the mocap axes is turned by the yaw in the room
    np.testing.assert_allclose(
        RoomTransform(up_axis="y", yaw_deg=90.0).orientation([1.0, 0, 0, 0]),
        [h, 0, 0, h],
        atol=1e-12,
    )
    # a level body stays level: its z axis (room) is up whatever its heading
    q = yup.orientation([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # 0.6 rad about Motive's up
    np.testing.assert_allclose(quat_to_matrix(q) @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-9)


def test_mocap_config_toml_and_overrides(tmp_path):
    f = tmp_path / "mocap.toml"
    f.write_text('[mocap]\nup_axis = "y"\nyaw_deg = 90.0\n[mocap.bodies]\nhat = "h0"\n')
    cfg = load_mocap_config(f, {"offset_m": [1.0, 2.0, 0.0], "yaw_deg": None})
    assert cfg.transform == RoomTransform("y", 90.0, (1.0, 2.0, 0.0))
    assert cfg.person_for("hat") == "h0" and cfg.person_for("drone") is None
    assert MocapConfig().person_for("Helmet 2") is None  # not a valid id, no map
    assert MocapConfig().person_for("h1") == "h1"
    assert parse_body_map(["Helmet 2=h1"]) == {"Helmet 2": "h1"}


@pytest.mark.parametrize(
    "text, match",
    [
        ("not toml [", "not TOML"),
        ('[mocap]\nup = "y"\n', "unknown keys"),
        ('[mocap]\nup_axis = "x"\n', "up axis"),
        ("[mocap]\noffset_m = [1, 2]\n", "offset"),
        ('[mocap]\noffset_m = ["a", 0, 0]\n', "numbers"),
        ('[mocap.bodies]\nhat = "h 0"\n', "person ids"),
    ],
)
def test_mocap_config_garbage(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_mocap_config(f, {})


# -- CLI errors (in process) ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--walk", "/nonexistent.csv"], "no such file"),
        (["--generate", "straight", "--rate", "0"], "--rate"),
        (["--generate", "zigzag"], "unknown walk generator"),
        (["--natnet", "10.0.0.1"], "pip install natnet"),
        (["--motioncapture", "vicon", "10.0.0.1"], "pip install motioncapture"),
        (["--natnet", "h", "--body", "hat"], "NAME=PERSON_ID"),
        (["--natnet", "h", "--mocap-option", "multicast"], "KEY=VALUE"),
        (["--motioncapture", "kinect", "h"], "unknown mocap type"),
    ],
)
def test_cli_errors_are_one_line(capsys, monkeypatch, argv, match):
    # the optional extras may be installed here: hide them, as on a machine without them
    monkeypatch.setitem(sys.modules, "natnet", None)
    monkeypatch.setitem(sys.modules, "motioncapture", None)
    assert wary_main(["mocap-bridge", *argv, "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("wary mocap-bridge: error:") and match in err[-1]


# -- the real bridge over zenoh ------------------------------------------------------------------


class Listener:
    def __init__(self):
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session(ZenohSettings.listening(self.ep))
        self.q = ReceiveQueue()
        self.sub = Subscriber(self.session, "wary/humans/*/pose", self.q)
        self.got: list = []

    def collect(self, n):
        self.got.extend(self.q.drain())
        return len(self.got) >= n

    def close(self):
        self.sub.close()
        self.session.close()


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_redraws_only_at_a_terminal(caplog):
    tty = _Tty()
    p = Progress(tty, quiet=False)
    p.update("1/3")
    p.update("2/3")
    p.update("3/3", final=True)
    assert tty.getvalue() == "\r1/3\r2/3\r3/3\n" and not caplog.records
    pipe = io.StringIO()
    p = Progress(pipe, quiet=False, every_s=3600.0)
    with caplog.at_level(logging.INFO, logger="tools.bridge_cli"):
        for i in range(1, 100):
            p.update(f"{i}/100")
        p.update("100/100", final=True)
    assert pipe.getvalue() == ""  # records only, through logging
    assert [r.getMessage() for r in caplog.records] == ["1/100", "100/100"]
    quiet = io.StringIO()
    Progress(quiet, quiet=True).update("x", final=True)
    assert quiet.getvalue() == ""


@pytest.fixture
def listener():
    li = Listener()
    yield li
    li.close()


def write_walk(path: Path, n: int, dt_s: float) -> np.ndarray:
    t = np.arange(n) * dt_s
    xy = np.column_stack([1.5 - 0.05 * np.arange(n), -0.9 + 0.05 * np.arange(n)])
    rows = ["t,x,y"] + [f"{a:.3f},{b:.4f},{c:.4f}" for a, b, c in zip(t, *xy.T, strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return xy


@pytest.mark.network
def test_bridge_process_publishes_a_walk_in_order(tmp_path, listener):
    xy = write_walk(tmp_path / "w.csv", 40, 0.05)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "tools.cli", "mocap-bridge", "--walk", str(tmp_path / "w.csv")]
    cmd += ["--rate", "4", "--id", "h0", "--connect", listener.ep]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "40/40 poses" in proc.stderr
    # stderr is a pipe: log records, not a progress line redrawn with carriage returns (which
    # journald would keep as one entry for the whole replay)
    lines = proc.stderr.strip().splitlines()
    assert lines and all(x.startswith("INFO tools.bridge_cli: ") for x in lines), lines
    assert lines[-1].startswith("INFO tools.bridge_cli: mocap-bridge: 40/40 poses")
    assert wait_until(lambda: listener.collect(40), 5.0)
    validator = PoseValidator(PAPER_ROOM)
    msgs = []
    for key, payload, rx_s in listener.got:
        out = validator.validate(payload, rx_s, key)
        assert isinstance(out, PoseMessage), out
        msgs.append(out)
    assert [m.seq for m in msgs] == list(range(40))
    assert {m.person_id for m in msgs} == {"h0"}
    np.testing.assert_allclose([m.p_room_m[:2] for m in msgs], xy, atol=1e-4)
    assert all(m.p_room_m[2] == 1.7 for m in msgs)
    dts = np.diff([m.t_s for m in msgs])
    np.testing.assert_allclose(dts, 0.05 / 4, atol=1e-6)  # source time / rate, stamped not jittered
    assert abs(msgs[-1].t_s - time.time()) < 10.0  # shifted to now


@pytest.mark.network
def test_bridge_replays_recorded_bag_inside_the_paper_room(listener, capsys):
    bag = DATA / "pilot_walks_same_room" / "sylvia_diagonal.bag"
    if not bag.exists():
        pytest.skip(f"recorded walks not found at {DATA}")
    argv = ["mocap-bridge", "--walk", str(bag), "--rate", "10", "--duration", "0.5"]
    assert wary_main([*argv, "--connect", listener.ep, "--quiet"]) == 0
    assert wait_until(lambda: listener.collect(30), 5.0)
    v = PoseValidator(PAPER_ROOM)
    out = [v.validate(p, rx, k) for k, p, rx in listener.got]
    assert all(isinstance(o, PoseMessage) for o in out), v.counters()
    assert {o.person_id for o in out} == {"hat"}
    zs = [o.p_room_m[2] for o in out]
    assert 1.5 < min(zs) and max(zs) < 1.8  # the hat's recorded height, not the default


@pytest.mark.network
def test_bridge_generated_walk_loops_without_time_going_backwards(listener):
    argv = ["mocap-bridge", "--generate", "straight", "--seed", "3", "--id", "g1"]
    argv += ["--rate", "50", "--loop", "--duration", "0.6", "--quiet", "--connect", listener.ep]
    assert wary_main(argv) == 0
    assert wait_until(lambda: listener.collect(1), 5.0)
    time.sleep(0.2)
    listener.collect(0)
    msgs = [decode_pose(p) for _, p, _ in listener.got]
    assert len(msgs) > 100
    assert [m.seq for m in msgs] == list(range(len(msgs)))
    t = np.array([m.t_s for m in msgs])
    assert np.all(np.diff(t) > 0)
    # the walk's start is visited again: it looped
    xy = np.array([m.p_room_m[:2] for m in msgs])
    back_at_start = np.linalg.norm(xy - xy[0], axis=1) < 0.05
    assert np.any(back_at_start[len(msgs) // 4 :])


# -- live mocap paths, with the real optional clients (skipped when not installed) -------------


def _live_poses(listener, argv, n=20):
    assert wary_main(["mocap-bridge", *argv, "--quiet", "--connect", listener.ep]) == 0
    assert wait_until(lambda: listener.collect(n), 5.0)
    v = PoseValidator(PAPER_ROOM)
    out = [v.validate(p, rx, k) for k, p, rx in listener.got]
    assert all(isinstance(o, PoseMessage) for o in out), v.counters()
    return out


@pytest.mark.network
def test_motioncapture_mock_backend_through_the_bridge(listener):
    pytest.importorskip("motioncapture", reason="optional extra 'motioncapture' not installed")
    argv = ["--motioncapture", "mock", "localhost", "--duration", "1.0", "--body", "hat=h0"]
    argv += ["--mocap-option", "rigid_bodies=hat(1.0,0.5,1.7,1,0,0,0);drone(0,0,0,1,0,0,0)"]
    argv += ["--mocap-option", "rate=50", "--yaw-deg", "90", "--offset", "0.2", "0.1", "0"]
    out = _live_poses(listener, argv)
    assert {o.person_id for o in out} == {"h0"}  # the unmapped drone body is not published
    # (1.0, 0.5) turned 90 deg -> (-0.5, 1.0), then + (0.2, 0.1)
    np.testing.assert_allclose(out[-1].p_room_m, (-0.3, 1.1, 1.7), atol=1e-6)
    h = math.sqrt(0.5)  # the mock body, aligned with the mocap's axes, is turned 90 deg in the room
    np.testing.assert_allclose(out[-1].q_wxyz, (h, 0.0, 0.0, h), atol=1e-6)
    assert [o.seq for o in out] == list(range(len(out)))


@pytest.mark.network
def test_natnet_through_the_bridge_against_a_loopback_server(listener):
    pytest.importorskip("natnet", reason="optional extra 'natnet' not installed")
    from tests.natnet_fake import FakeNatNet

    h = math.sqrt(0.5)
    # Motive Y-up: 1.7 m up is y; -2.0 along Motive's z is 2.0 m north; turned 90 deg about y (up)
    server = FakeNatNet({7: ("hat", (1.0, 1.7, -2.0), (0.0, h, 0.0, h))})
    try:
        argv = ["--natnet", "127.0.0.1", "--duration", "1.5", "--body", "hat=h0"]
        argv += ["--mocap-option", "multicast=0", "--mocap-option", f"command_port={server.port}"]
        out = _live_poses(listener, argv)
    finally:
        server.close()
    assert {o.person_id for o in out} == {"h0"}
    np.testing.assert_allclose(out[-1].p_room_m, (1.0, 2.0, 1.7), atol=1e-6)
    np.testing.assert_allclose(out[-1].q_wxyz, (h, 0.0, 0.0, h), atol=1e-6)  # yaw about room z


@pytest.mark.network
def test_motioncapture_mock_sends_at_its_rate_option(listener):
    """libmotioncapture's mock ignores ``rate`` (a frame every 10 ms): the bridge paces it."""
    pytest.importorskip("motioncapture", reason="optional extra 'motioncapture' not installed")
    argv = ["mocap-bridge", "--motioncapture", "mock", "localhost", "--duration", "2.0"]
    argv += ["--mocap-option", "rigid_bodies=hat(1.0,0.5,1.7,1,0,0,0)", "--mocap-option", "rate=50"]
    assert wary_main([*argv, "--body", "hat=h0", "--quiet", "--connect", listener.ep]) == 0
    assert wait_until(lambda: listener.collect(60), 5.0)
    time.sleep(0.2)
    listener.collect(0)
    t = np.array([decode_pose(p).t_s for _, p, _ in listener.got])
    rate_hz = (t.size - 1) / (t[-1] - t[0])
    assert 45.0 <= rate_hz <= 55.0, f"{t.size} poses at {rate_hz:.1f} Hz, asked for 50"


def test_motioncapture_mock_rate_out_of_range_is_one_line():
    pytest.importorskip("motioncapture", reason="optional extra 'motioncapture' not installed")
    from companion.errors import InputError
    from tools.mocap_live import run_motioncapture

    for bad in ("0", "500", "fast"):
        with pytest.raises(
            InputError, match=rf"mock rate={bad!r}: want a number of Hz in \(0, 100\]"
        ):
            run_motioncapture("mock", "localhost", lambda f: None, lambda: True, {"rate": bad})


def test_natnet_timeout_names_the_exception():
    """No NatNet server on the port: the error ends with the exception's type, not ``()``."""
    pytest.importorskip("natnet", reason="optional extra 'natnet' not installed")
    from companion.errors import InputError
    from tools.mocap_live import run_natnet

    opts = {"multicast": "0", "command_port": str(free_port(socket.SOCK_DGRAM)), "timeout_s": "0.3"}
    with pytest.raises(InputError) as info:
        run_natnet("127.0.0.1", lambda f: None, lambda: True, opts)
    msg = str(info.value)
    assert "within 0.3 s (" in msg and "()" not in msg, msg
    reason = msg.rsplit("(", 1)[1].rstrip(")")
    assert reason[:1].isupper() and reason.split(":")[0].isidentifier(), msg  # e.g. TimeoutError
