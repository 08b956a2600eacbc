"""Readers of recorded walks: the real files in ../shared/data, round trips, and garbage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tools.walkio import (
    Walk,
    WalkFormatError,
    detect_format,
    drop_repeats,
    load_walk,
    load_walks,
    save_walk_csv,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
PILOT = DATA / "pilot_walks_same_room"
needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"recorded walks not found at {DATA} (../shared/data beside the repo)"
)


# ----------------------------------------------------------------------------- real recordings


@needs_data
@pytest.mark.parametrize(
    "name, n, duration_s, start_xy, end_xy",
    [
        ("sylvia_diagonal", 203, 12.63, (-2.01, -1.02), (0.78, 1.71)),
        ("sylvia_right_angle", 212, 13.18, (-2.02, -1.05), (0.83, -0.70)),
        ("sylvia_turn_around", 228, 14.18, (-2.04, -1.02), (-2.08, -1.20)),
        ("sylvia_on_phone", 457, 28.50, (-1.94, -1.01), (-1.50, 0.56)),
    ],
)
def test_pilot_bags(name, n, duration_s, start_xy, end_xy):
    walks = load_walks(PILOT / f"{name}.bag")  # default topic: /vicon/hat/hat
    assert len(walks) == 1
    w = walks[0]
    assert w.person_id == "hat"
    assert w.source.endswith(":/vicon/hat/hat")
    assert len(w) == n
    assert w.duration_s == pytest.approx(duration_s, abs=0.01)
    assert (len(w) - 1) / w.duration_s == pytest.approx(16.0, abs=0.1)  # logger rate
    assert w.t_s[0] == 0.0 and np.all(np.diff(w.t_s) > 0)
    assert w.t_origin_s == pytest.approx(1.5164e9, rel=1e-4)  # January 2018, Unix time
    np.testing.assert_allclose(w.xy_m[0], start_xy, atol=0.01)
    np.testing.assert_allclose(w.xy_m[-1], end_xy, atol=0.01)
    assert w.z_m is not None and np.median(w.z_m) == pytest.approx(1.67, abs=0.03)  # the hat
    # inside the paper's room give or take 0.2 m (turn_around ends 0.16 m south of y = -1.04)
    assert w.xy_m[:, 0].min() > -2.2 and w.xy_m[:, 0].max() < 1.86
    assert w.xy_m[:, 1].min() > -1.24 and w.xy_m[:, 1].max() < 2.82


@needs_data
def test_turn_around_returns_to_its_start():
    w = load_walk(PILOT / "sylvia_turn_around.bag")
    far = np.linalg.norm(w.xy_m - w.xy_m[0], axis=1)
    assert far.max() > 1.5  # it went out...
    assert far[-1] < 0.25  # ...and came back within a quarter metre of (-2.04, -1.02)


@needs_data
def test_pilot_repeats_kept_then_dropped():
    w = load_walk(PILOT / "sylvia_diagonal.bag")
    same = np.all(np.diff(w.xy_m, axis=0) == 0, axis=1)
    assert same.sum() == 53  # the logger's repeats are kept as recorded
    d = drop_repeats(w)
    assert len(d) == 203 - 53
    assert np.all(np.any(np.diff(d.xy_m, axis=0) != 0, axis=1))
    assert d.t_s[0] == w.t_s[0] and d.t_s[-1] <= w.t_s[-1]
    # without repeats, no interval reads as standing still in the middle of the walk
    v = d.speeds_mps()
    assert np.median(v) == pytest.approx(0.55, abs=0.03)
    assert np.median(w.speeds_mps()) < np.median(v)


@needs_data
def test_bag_other_topic_and_pose2d():
    w = load_walk(PILOT / "sylvia_diagonal.bag", topic="/pose/hat/hat")  # PoseStamped
    assert len(w) == 202 and w.person_id == "hat"
    np.testing.assert_allclose(w.xy_m[-1], (0.78, 1.71), atol=0.02)
    w2 = load_walk(PILOT / "sylvia_diagonal.bag", topic="/vicon/hat/hat_2d")  # Pose2D: no z
    assert w2.z_m is None and len(w2) == 202


@needs_data
def test_bag_missing_topic_lists_topics():
    with pytest.raises(
        WalkFormatError, match=r"sylvia_diagonal\.bag: no topic '/nope'.*/vicon/hat/hat"
    ):
        load_walks(PILOT / "sylvia_diagonal.bag", topic="/nope")
    with pytest.raises(WalkFormatError, match="not a pose type"):
        load_walks(PILOT / "sylvia_diagonal.bag", topic="/rosout")


@needs_data
def test_eth_obsmat_time_step():
    walks = load_walks(DATA / "eth_ucy" / "seq_eth" / "obsmat.txt")
    assert detect_format(DATA / "eth_ucy" / "seq_eth" / "obsmat.txt") == "eth"
    assert len(walks) == 360 and sum(len(w) for w in walks) == 8908
    # frames are every 6th video frame; one annotated step is 0.4 s
    assert walks[0].t_origin_s == pytest.approx(780 / 6 * 0.4)
    for w in walks:
        if len(w) > 1:
            np.testing.assert_allclose(np.diff(w.t_s), 0.4, atol=1e-9)
    assert walks[0].z_m is None
    np.testing.assert_allclose(walks[0].xy_m[0], (8.4568443, 3.5880664))  # columns 2 and 4
    # outdoor walking speeds: median about 1.2-1.5 m/s
    v = np.concatenate([w.speeds_mps() for w in walks])
    assert 1.0 < np.median(v) < 1.6


@needs_data
def test_hotel_obsmat_agrees_with_the_2p5hz_copy():
    a = load_walks(DATA / "eth_ucy" / "seq_hotel" / "obsmat.txt")
    b = load_walks(DATA / "eth_ucy" / "ucy_and_hotel_2p5hz" / "biwi_hotel.txt")
    assert (len(a), sum(map(len, a))) == (390, 6544)
    assert (len(b), sum(map(len, b))) == (389, 6543)
    wa = {w.person_id: w for w in a}["5"]
    wb = {w.person_id: w for w in b}["5"]
    assert len(wa) == len(wb)
    np.testing.assert_allclose(np.diff(wa.t_s), 0.4)
    np.testing.assert_allclose(wa.t_s + wa.t_origin_s, wb.t_s + wb.t_origin_s + 0.04, atol=1e-9)
    np.testing.assert_allclose(wa.xy_m, wb.xy_m, atol=0.15)  # the copy is rounded/re-fitted


@needs_data
@pytest.mark.parametrize(
    "name, persons, rows",
    [
        ("crowds_zara01.txt", 148, 5153),
        ("crowds_zara02.txt", 204, 9722),
        ("students003.txt", 434, 17953),
        ("uni_examples.txt", 118, 2747),
    ],
)
def test_ucy(name, persons, rows):
    walks = load_walks(DATA / "eth_ucy" / "ucy_and_hotel_2p5hz" / name)
    assert len(walks) == persons and sum(map(len, walks)) == rows
    for w in walks:
        if len(w) > 1:
            np.testing.assert_allclose(np.diff(w.t_s), 0.4, atol=1e-9)


@needs_data
@pytest.mark.parametrize(
    "name, persons, rows", [("exp-1-run-2", 87, 2180), ("exp-3-run-2", 126, 2721)]
)
def test_thor(name, persons, rows):
    walks = load_walks(DATA / "thor" / f"{name}.csv")
    assert len(walks) == persons and sum(map(len, walks)) == rows
    dts = np.concatenate([np.diff(w.t_s) for w in walks])
    assert np.median(dts) == pytest.approx(0.41, abs=0.01)  # about 2.5 Hz
    v = np.concatenate([w.speeds_mps() for w in walks])
    assert 0.5 < np.median(v) < 1.3  # indoor goal-directed walking
    w = load_walk(DATA / "thor" / f"{name}.csv", person=walks[0].person_id)
    assert w.person_id == walks[0].person_id


@needs_data
def test_load_walk_picks_longest_and_named():
    w = load_walk(DATA / "thor" / "exp-1-run-2.csv")
    walks = load_walks(DATA / "thor" / "exp-1-run-2.csv")
    assert w.duration_s == max(x.duration_s for x in walks)
    with pytest.raises(WalkFormatError, match="no person 'ghost'; persons: 12001, 12002"):
        load_walk(DATA / "thor" / "exp-1-run-2.csv", person="ghost")


@needs_data
def test_frame_offset():
    a = load_walk(PILOT / "sylvia_diagonal.bag")
    b = load_walk(PILOT / "sylvia_diagonal.bag", frame_offset_m=(1.0, -2.0))
    np.testing.assert_allclose(b.xy_m - a.xy_m, np.tile([1.0, -2.0], (len(a), 1)))


# ----------------------------------------------------------------------------- CSV round trip


def test_csv_round_trip(tmp_path):
    w1 = Walk("a", np.array([0.0, 0.5, 1.0]), np.array([[0, 0], [0.2, 0.1], [0.4, 0.2]]), None, "x")
    w2 = Walk("b", np.array([0.25, 0.75]), np.array([[1.0, 1.0], [1.1, 0.9]]), None, "x")
    f = tmp_path / "walk.csv"
    save_walk_csv(f, [w1, w2])
    assert f.read_text().splitlines()[0] == "t,x,y,id"
    assert detect_format(f) == "csv"
    back = {w.person_id: w for w in load_walks(f)}
    for w in (w1, w2):
        np.testing.assert_array_equal(back[w.person_id].t_s, w.t_s)
        np.testing.assert_array_equal(back[w.person_id].xy_m, w.xy_m)


def test_csv_with_z_and_without_id(tmp_path):
    f = tmp_path / "w.csv"
    f.write_text("x,y,z,t\n1,2,1.7,0\n1.5,2,1.7,0.5\n")
    (w,) = load_walks(f)
    assert w.person_id == "0"
    np.testing.assert_array_equal(w.z_m, [1.7, 1.7])
    np.testing.assert_array_equal(w.xy_m, [[1, 2], [1.5, 2]])
    assert w.speeds_mps().tolist() == [1.0]


def test_walk_invariants():
    with pytest.raises(ValueError, match="backwards"):
        Walk("a", np.array([1.0, 0.0]), np.zeros((2, 2)), None, "x")
    with pytest.raises(ValueError, match="shape"):
        Walk("a", np.array([0.0, 1.0]), np.zeros((3, 2)), None, "x")
    with pytest.raises(ValueError, match="non-finite"):
        Walk("a", np.array([0.0, 1.0]), np.array([[0, 0], [np.nan, 0]]), None, "x")
    w = Walk("a", np.array([0.0, 1.0]), np.zeros((2, 2)), None, "x")
    with pytest.raises(ValueError):
        w.xy_m[0, 0] = 3.0  # read-only: a Walk is a value


def test_drop_repeats_keeps_first_of_each_run():
    xy = np.array([[0, 0], [0, 0], [0, 0], [1, 0], [1, 0], [2, 0]], dtype=float)
    w = Walk("a", np.arange(6) * 0.1, xy, None, "x")
    d = drop_repeats(w)
    np.testing.assert_allclose(d.t_s, [0.0, 0.3, 0.5])
    np.testing.assert_array_equal(d.xy_m, [[0, 0], [1, 0], [2, 0]])


# ----------------------------------------------------------------------------- garbage


def _write(tmp_path: Path, name: str, text: str) -> Path:
    f = tmp_path / name
    f.write_text(text)
    return f


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("empty.csv", "", "empty file"),
        ("blank.csv", "\n\n  \n", "empty file"),
        ("header_only.csv", "t,x,y\n", "a header but no data rows"),
        ("no_y.csv", "t,x,id\n0,1,a\n", "lacks column.*y"),
        ("no_txy.csv", "time_of_day,east\n0,1\n", "lacks column.*t, x, y"),
        ("word.csv", "t,x,y\n0,1,2\n0.1,one,2\n", "line 3: not a number: 'one'"),
        ("nan.csv", "t,x,y\n0,1,2\n0.1,nan,2\n", "line 3: non-finite value 'nan'"),
        ("inf.csv", "t,x,y\n0,1,2\n0.1,1,-inf\n", "line 3: non-finite"),
        ("short.csv", "t,x,y\n0,1\n", "line 2: 2 columns"),
        ("unsorted.csv", "t,x,y\n0,1,2\n1,1,2\n0.5,1,2\n", "line 4: time goes backwards"),
        ("thor_bad.csv", "0.1,1,2.0,3.0,0,0\n0.5,1,abc,3,0,0\n", "line 2: not a number: 'abc'"),
        ("thor_unsorted.csv", "1.0,1,2,3,0,0\n0.5,1,2,3,0,0\n", "line 2: time goes backwards"),
        ("obsmat.txt", "1 1 2 0 3 0 0 0\n11 1 nan 0 3 0 0 0\n", "line 2: non-finite"),
        ("ucy.txt", "10\t1\t1.0\t2.0\n0\t1\t1.5\t2.0\n", "line 2: time goes backwards"),
        ("ucy_frac.txt", "10.5\t1\t1.0\t2.0\n", "frame number 10.5 is not an integer"),
        ("seven.txt", "1 2 3 4 5 6 7\n", "unknown format: 7 whitespace-separated columns"),
        ("three.csv", "1,2,3\n", "unknown format: a CSV without header must have 6 columns"),
        ("words.txt", "hello world\n", "unknown format"),
    ],
)
def test_garbage_text(tmp_path, name, text, match):
    f = _write(tmp_path, name, text)
    with pytest.raises(WalkFormatError, match=match) as exc:
        load_walks(f)
    assert str(exc.value).startswith(str(f)), "the message names the file"
    assert "\n" not in str(exc.value)


def test_garbage_binary_and_missing(tmp_path):
    f = tmp_path / "noise.dat"
    f.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(WalkFormatError, match="noise.dat: not a text file and not a ROS bag"):
        load_walks(f)
    with pytest.raises(WalkFormatError, match="nowhere.csv: no such file"):
        load_walks(tmp_path / "nowhere.csv")
    with pytest.raises(WalkFormatError, match="not a ROS 2 bag"):
        load_walks(tmp_path)
    g = _write(tmp_path, "w.csv", "t,x,y\n0,1,2\n")
    with pytest.raises(WalkFormatError, match="unknown format 'gpx'"):
        load_walks(g, fmt="gpx")
    with pytest.raises(WalkFormatError, match="frame_offset_m"):
        load_walks(g, frame_offset_m=(0.0, float("nan")))


def test_garbage_bag(tmp_path):
    f = tmp_path / "broken.bag"
    f.write_bytes(b"#ROSBAG V2.0\n" + b"\x00\x01garbage" * 50)
    with pytest.raises(WalkFormatError, match="broken.bag: cannot read as a ROS bag"):
        load_walks(f)


# ----------------------------------------------------------------------------- ROS 2 bags


def _ros2_bag(path: Path, topic: str, poses: list[tuple[float, float, float, float]]) -> None:
    """A ROS 2 bag with PoseStamped on ``topic`` (header stamps t; log times 1 ms apart)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    Point = ts.types["geometry_msgs/msg/Point"]
    Quat = ts.types["geometry_msgs/msg/Quaternion"]
    String = ts.types["std_msgs/msg/String"]
    with Writer(path, version=8) as w:
        c = w.add_connection(topic, PoseStamped.__msgtype__, typestore=ts)
        s = w.add_connection("/chatter", String.__msgtype__, typestore=ts)
        for k, (t, x, y, z) in enumerate(poses):
            sec = int(t)
            msg = PoseStamped(
                header=Header(
                    stamp=Time(sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id="w"
                ),
                pose=Pose(position=Point(x=x, y=y, z=z), orientation=Quat(x=0, y=0, z=0, w=1)),
            )
            w.write(c, 10**9 + k * 10**6, ts.serialize_cdr(msg, PoseStamped.__msgtype__))
        w.write(s, 10**9, ts.serialize_cdr(String(data="hi"), String.__msgtype__))


def test_ros2_bag_dir(tmp_path):
    bag = tmp_path / "walk2"
    _ros2_bag(
        bag,
        "/person/pose",
        [(100.0, 0.0, 0.0, 1.7), (100.5, 0.25, 0.0, 1.7), (101.0, 0.5, 0.1, 1.7)],
    )
    (w,) = load_walks(bag)  # the only pose-like topic
    assert w.person_id == "pose" and w.t_origin_s == 100.0
    np.testing.assert_allclose(w.t_s, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(w.xy_m[-1], (0.5, 0.1))
    (db3,) = bag.glob("*.db3")
    assert load_walk(db3).person_id == "pose"  # the file inside the directory works too
    with pytest.raises(WalkFormatError, match=r"no topic '/vicon/hat/hat'.*/chatter.*/person/pose"):
        load_walks(bag, topic="/vicon/hat/hat")


def test_ros2_bag_time_backwards(tmp_path):
    bag = tmp_path / "back"
    _ros2_bag(bag, "/p", [(100.0, 0.0, 0.0, 1.7), (99.0, 0.25, 0.0, 1.7)])
    with pytest.raises(WalkFormatError, match="header time goes backwards"):
        load_walks(bag)


def test_ros2_bag_without_pose_topic(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    String = ts.types["std_msgs/msg/String"]
    bag = tmp_path / "chat"
    with Writer(bag, version=8) as w:
        s = w.add_connection("/chatter", String.__msgtype__, typestore=ts)
        w.write(s, 1, ts.serialize_cdr(String(data="hi"), String.__msgtype__))
    with pytest.raises(WalkFormatError, match=r"no pose-like topic in the bag; topics: /chatter"):
        load_walks(bag)


def test_ros2_mcap_pose_with_covariance(tmp_path):
    import shutil

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    msgtype = "geometry_msgs/msg/PoseWithCovarianceStamped"
    bag = tmp_path / "mc"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/people/ann", msgtype, typestore=ts)
        for k in range(4):
            msg = t[msgtype](
                header=t["std_msgs/msg/Header"](
                    stamp=t["builtin_interfaces/msg/Time"](sec=50 + k, nanosec=500_000_000),
                    frame_id="room",
                ),
                pose=t["geometry_msgs/msg/PoseWithCovariance"](
                    pose=t["geometry_msgs/msg/Pose"](
                        position=t["geometry_msgs/msg/Point"](x=0.2 * k, y=1.0, z=1.6),
                        orientation=t["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
                    ),
                    covariance=np.zeros(36),
                ),
            )
            w.write(c, (50 + k) * 10**9, ts.serialize_cdr(msg, msgtype))
    (w1,) = load_walks(bag)
    assert w1.person_id == "ann" and w1.t_origin_s == 50.5
    np.testing.assert_allclose(w1.t_s, [0, 1, 2, 3])
    np.testing.assert_allclose(w1.xy_m[:, 0], [0, 0.2, 0.4, 0.6])
    solo = tmp_path / "solo.mcap"  # a bare .mcap file, outside its bag directory
    shutil.copy(next(bag.glob("*.mcap")), solo)
    np.testing.assert_allclose(load_walk(solo).xy_m, w1.xy_m)


def test_save_refuses_bad_input_and_speeds_at_equal_times(tmp_path):
    with pytest.raises(ValueError, match="no walks"):
        save_walk_csv(tmp_path / "x.csv", [])
    bad = Walk("a,b", np.array([0.0]), np.zeros((1, 2)), None, "x")
    with pytest.raises(ValueError, match="contains ','"):
        save_walk_csv(tmp_path / "x.csv", bad)
    w = Walk("a", np.array([0.0, 0.0, 1.0]), np.array([[0, 0], [1, 0], [2, 0]]), None, "x")
    v = w.speeds_mps()
    assert np.isnan(v[0]) and v[1] == 1.0  # equal times are allowed; their speed is undefined
    f = tmp_path / "z.csv"
    wz = Walk("p", np.array([0.0, 0.1]), np.zeros((2, 2)), np.array([1.6, 1.7]), "x")
    save_walk_csv(f, wz)
    assert f.read_text().splitlines()[0] == "t,x,y,id,z"
    np.testing.assert_array_equal(load_walk(f).z_m, [1.6, 1.7])
