"""Fuzzing the walk readers (tools/walkio.py): walk CSV, ETH/UCY, THÖR, ROS 1 and ROS 2 bags.

Property (docs/fuzzing.md): any file either loads into walks that satisfy ``Walk``'s invariants
(non-empty, finite, time non-decreasing, the file's clock rebased to its earliest sample, the
source naming the file), or raises ``WalkFormatError`` whose one-line message names the file.

Seeds are the real recordings in ../shared/data (the first rows of each text format, and a small
ROS 1 bag and a ROS 2 MCAP bag cut from a pilot walk), mutated byte-wise: bit flips, overwrites,
deletions, insertions, truncations, duplicated spans.  Text files are also generated from a
grammar of hostile cells (NaN, inf, 1e309, empty, quotes, NULs, stray carriage returns).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from tests.fuzzutil import assert_clean_rejection, edits, fuzz_settings, mutate
from tools.walkio import FORMATS, Walk, WalkFormatError, load_walk, load_walks

TEXT_SEEDS = {
    "eth": ("eth_ucy/seq_eth/obsmat.txt", "obsmat.txt"),
    "ucy": ("eth_ucy/ucy_and_hotel_2p5hz/crowds_zara01.txt", "crowds.txt"),
    "thor": ("thor/exp-1-run-2.csv", "thor.csv"),
}
PILOT_BAG = "pilot_walks_same_room/sylvia_diagonal.bag"
BAG_TOPICS = ("/vicon/hat/hat", "/pose/hat/hat", "/vicon/hat/hat_2d")
BAG_MESSAGES_PER_TOPIC = 10

# the readers refuse overflowing values; numpy's warning on the way is expected
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")


# ----------------------------------------------------------------------------- seeds


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_walkio")


@pytest.fixture(scope="module")
def text_seeds(shared_data) -> dict[str, bytes]:
    """The first 40 rows of each published text format, bytes exactly as recorded."""
    out = {}
    for fmt, (rel, _) in TEXT_SEEDS.items():
        with (shared_data / rel).open("rb") as fh:
            out[fmt] = b"".join(fh.readline() for _ in range(40))
    return out


@pytest.fixture(scope="module")
def small_bag(shared_data, work) -> bytes:
    """A ROS 1 bag of the first messages of three topics of a real pilot walk (rosbags writer,
    raw message bytes copied as recorded)."""
    from rosbags.rosbag1 import Reader, Writer

    out = work / "seed.bag"
    with Reader(shared_data / PILOT_BAG) as r, Writer(out) as w:
        conns = {}
        for c in r.connections:
            if c.topic in BAG_TOPICS and c.topic not in conns:
                conns[c.topic] = w.add_connection(
                    c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest
                )
        n = dict.fromkeys(conns, 0)
        for c, t_ns, raw in r.messages():
            if c.topic in conns and n[c.topic] < BAG_MESSAGES_PER_TOPIC:
                n[c.topic] += 1
                w.write(conns[c.topic], t_ns, raw)
    assert set(n.values()) == {BAG_MESSAGES_PER_TOPIC}
    (walk,) = load_walks(out)  # the seed itself reads: the person's hat
    assert walk.person_id == "hat" and len(walk) == BAG_MESSAGES_PER_TOPIC
    return out.read_bytes()


@pytest.fixture(scope="module")
def small_ros2_bag(shared_data, work) -> dict[str, bytes]:
    """A ROS 2 bag (MCAP storage) holding the same real hat poses, re-serialised as CDR."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = work / "seed_ros2"
    with (
        AnyReader([shared_data / PILOT_BAG]) as r,
        Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w,
    ):
        conns = [c for c in r.connections if c.topic == "/vicon/hat/hat"]
        out = w.add_connection("/vicon/hat/hat", conns[0].msgtype, typestore=ts)
        for k, (c, t_ns, raw) in enumerate(r.messages(connections=conns)):
            if k == BAG_MESSAGES_PER_TOPIC:
                break
            msg = r.deserialize(raw, c.msgtype)
            w.write(out, t_ns, ts.serialize_cdr(msg, c.msgtype))
    files = {p.name: p.read_bytes() for p in bag.iterdir()}
    (walk,) = load_walks(bag)
    assert walk.person_id == "hat" and len(walk) == BAG_MESSAGES_PER_TOPIC
    return files


# ----------------------------------------------------------------------------- the property


def _load_property(path: Path, **kw) -> list[Walk] | None:
    """load_walks(path) gives valid walks, or a WalkFormatError naming the file."""
    try:
        walks = load_walks(path, **kw)
    except WalkFormatError as exc:
        assert_clean_rejection(exc, WalkFormatError, str(path))
        return None
    assert isinstance(walks, list) and walks
    t_min = math.inf
    for w in walks:
        assert isinstance(w, Walk) and isinstance(w.person_id, str) and w.person_id
        n = len(w)
        assert n >= 1 and w.t_s.shape == (n,) and w.xy_m.shape == (n, 2)
        assert np.all(np.isfinite(w.t_s)) and np.all(np.isfinite(w.xy_m))
        assert np.all(np.diff(w.t_s) >= 0) and math.isfinite(w.t_origin_s)
        assert w.z_m is None or (w.z_m.shape == (n,) and np.all(np.isfinite(w.z_m)))
        assert str(path) in w.source and w.source.split(":")[0] in FORMATS
        t_min = min(t_min, float(w.t_s[0]))
    if walks[0].source.startswith("bag:"):
        assert len(walks) == 1 and walks[0].t_s[0] == 0.0
    else:
        assert t_min == 0.0  # one clock per file, rebased to its earliest sample
    assert load_walk(path, **kw).person_id in {w.person_id for w in walks}
    return walks


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ----------------------------------------------------------------------------- text formats

_cell = st.one_of(
    st.sampled_from(
        [
            "0",
            "1.5",
            "-2",
            "7e2",
            "nan",
            "inf",
            "-inf",
            "1e308",
            "-1e308",
            "1e309",
            "",
            " ",
            "abc",
            "0x10",
            "1_000",
            "\u0661",
            "\x00",
            '"',
            '"1,2"',
            "\r",
            "1.7976931348623157e308",
        ]
    ),  # fmt: skip
    st.floats().map(repr),
    st.integers().map(str),
    st.text(max_size=6),
)
_header_name = st.one_of(
    st.sampled_from(["t", "t_s", "time", "x", "x_m", "y", "y_m", "z", "id", "person", " X "]),
    st.text(max_size=5),
)


@st.composite
def csv_texts(draw: st.DrawFn) -> bytes:
    header = draw(st.lists(_header_name, max_size=6))
    rows = draw(st.lists(st.lists(_cell, max_size=7), max_size=12))
    sep = draw(st.sampled_from([",", ",", "\t", " ", ";"]))
    nl = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    lines = [sep.join(header)] if draw(st.booleans()) or not rows else []
    lines += [sep.join(r) for r in rows]
    return nl.join(lines).encode("utf-8", errors="surrogatepass")


@fuzz_settings(80)
@given(
    csv_texts(), st.sampled_from(["walk.csv", "walk.txt"]), st.sampled_from([None, *FORMATS[:1]])
)
@example(b"t,x,y\n1e308,0,0\n-1e308,0,0\n", "walk.csv", "csv")  # t - t0 overflows to inf
@example(b"t,x,y\n0,1e308,0\n", "walk.csv", None)
@example(b"t,x,y\n0," + b"1" * 200_000 + b",0\n", "walk.csv", "csv")  # beyond csv's field limit
@example(b't,x,y\n0,"1\n2",0\n', "walk.csv", "csv")
def test_walk_csv_from_grammar(work, data, name, fmt):
    path = _write(work / name, data)
    _load_property(path, fmt=fmt)
    _load_property(path, fmt=fmt, frame_offset_m=(1e308, -1e308))


_frames = st.one_of(st.integers(-5, 10**6), st.sampled_from([1e308, -1e308, 2**70, 1e-300]))


@st.composite
def eth_ucy_texts(draw: st.DrawFn) -> bytes:
    """Rows with numeric frame/id/x/y columns, hostile values mixed in."""
    ncol = draw(st.sampled_from([4, 8, 6]))
    sep = {4: "\t", 8: "   ", 6: ","}[ncol]
    rows = []
    for _ in range(draw(st.integers(1, 10))):
        cells = [repr(float(draw(_frames))), repr(float(draw(st.integers(0, 4))))]
        cells += [draw(_cell) if draw(st.integers(0, 9)) == 0 else repr(draw(st.floats(-50, 50)))
                  for _ in range(ncol - 2)]  # fmt: skip
        rows.append(sep.join(cells))
    return "\n".join(rows).encode("utf-8", errors="surrogatepass")


@fuzz_settings(80)
@given(eth_ucy_texts())
@example(b"-1e308\t1\t0\t0\n1e308\t1\t0\t0\n")  # frame difference overflows to inf
@example(b"1e308\t1\t0\t0\n-1e308\t1\t0\t0\n")
@example(b"0\t1\t0\t0\n1e308\t1\t0\t0\n")  # t = frame * 0.4 / step overflows
@example(b"-1e308,1,0,0,0,0\n1e308,1,0,0,0,0\n")  # THOR times whose difference overflows
def test_eth_ucy_thor_from_grammar(work, data):
    path = _write(work / "scene.txt", data)
    _load_property(path)
    for fmt in ("eth", "ucy", "thor"):
        _load_property(path, fmt=fmt)


@fuzz_settings(100)
@given(st.sampled_from(sorted(TEXT_SEEDS)), edits)
def test_real_text_files_mutated(work, text_seeds, fmt, es):
    path = _write(work / TEXT_SEEDS[fmt][1], mutate(text_seeds[fmt], es))
    _load_property(path)
    _load_property(path, fmt=fmt)


def test_real_text_seeds_load(work, text_seeds):
    """The seeds themselves read as their format (so mutations start from valid files)."""
    for fmt, data in text_seeds.items():
        walks = _load_property(_write(work / TEXT_SEEDS[fmt][1], data))
        assert walks is not None and walks[0].source.startswith(f"{fmt}:")
        assert sum(len(w) for w in walks) == 40


@fuzz_settings(100)
@given(st.binary(max_size=3000), st.sampled_from(["x.csv", "x.txt", "x.bag", "x.mcap", "x.db3"]))
@example(b"#ROSBAG V2.0\n", "x.txt")
@example(b"\xef\xbb\xbft,x,y\n0,0,0\n", "x.csv")  # a UTF-8 byte-order mark before the header
def test_random_bytes_any_name(work, data, name):
    _load_property(_write(work / name, data))


# ----------------------------------------------------------------------------- bags


@fuzz_settings(60)
@given(edits)
def test_real_ros1_bag_mutated(work, small_bag, es):
    _load_property(_write(work / "walk.bag", mutate(small_bag, es)))


@fuzz_settings(60)
@given(st.integers(0, 10**6), st.sampled_from([None, "/pose/hat/hat", "/vicon/hat/hat_2d"]))
def test_real_ros1_bag_truncated(work, small_bag, cut, topic):
    data = small_bag[: cut % (len(small_bag) + 1)]
    _load_property(_write(work / "cut.bag", data), topic=topic)


@fuzz_settings(60)
@given(st.binary(max_size=2000), st.booleans())
def test_synthetic_garbage_bags(work, tail, with_magic):
    head = b"#ROSBAG V2.0\n" if with_magic else b""
    _load_property(_write(work / "garbage.bag", head + tail))


@fuzz_settings(40)
@given(st.sampled_from(["metadata.yaml", "mcap"]), edits)
def test_real_ros2_bag_mutated(work, small_ros2_bag, part, es):
    bag = work / "ros2_walk"
    bag.mkdir(exist_ok=True)
    for p in bag.iterdir():
        p.unlink()
    for name, data in small_ros2_bag.items():
        is_part = name == "metadata.yaml" if part == "metadata.yaml" else name.endswith(".mcap")
        (bag / name).write_bytes(mutate(data, es) if is_part else data)
    _load_property(bag)
    (mcap,) = bag.glob("*.mcap")
    _load_property(mcap)
