"""MCAP flight log: round trip through mcap's own reader, and a SIGKILLed writer loses <= ~1 s."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.flightlog import CHANNELS, FlightLog, encode_json, read_log

REPO = Path(__file__).resolve().parents[1]


def test_round_trip_with_mcap_reader(tmp_path):
    path = tmp_path / "flight.mcap"
    t0 = 1_700_000_000_000_000_000
    with FlightLog(path) as log:
        for i in range(100):
            t = t0 + i * 20_000_000
            log.log("/poses", {"id": "h0", "p": [0.01 * i, 0.0, 1.7], "seq": i}, t, t - 5_000_000)
            log.log("/setpoint", {"pos_enu_m": np.array([0.0, 1.0, 1.5]), "i": i}, t)
        log.log("/poses_dropped", {"reason": "teleport", "detail": "moved 10 m"}, t0)
        log.log("/telemetry", {"pos_enu_m": [float("nan"), 0.0, 1.0]}, t0)
        log.log("/forecast", {"cells": [[0.1, 0.2]]}, t0)  # extra topics by name
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert set(CHANNELS) | {"/forecast"} <= topics
        poses = [(m.log_time, m.publish_time, m.data) for _, ch, m in reader.iter_messages()
                 if ch.topic == "/poses"]  # fmt: skip
    assert len(poses) == 100
    assert poses[0][0] == t0 and poses[0][1] == t0 - 5_000_000
    recs = list(read_log(path))
    assert len(recs) == 203
    sp = [r for r in recs if r.topic == "/setpoint"]
    assert sp[7].data == {"pos_enu_m": [0.0, 1.0, 1.5], "i": 7}
    tel = next(r for r in recs if r.topic == "/telemetry")
    assert tel.data["pos_enu_m"] == [None, 0.0, 1.0]  # NaN logged as null, valid JSON
    drop = next(r for r in recs if r.topic == "/poses_dropped")
    assert drop.data["reason"] == "teleport"


WRITER = """
import sys, time
from companion.flightlog import FlightLog
log = FlightLog(sys.argv[1], flush_interval_s=1.0)
print("ready", flush=True)
i = 0
while True:
    now_ns = time.time_ns()
    log.log("/poses", {"i": i, "wall_ns": now_ns}, now_ns)
    i += 1
    time.sleep(0.01)
"""


@pytest.mark.slow
def test_sigkilled_writer_loses_at_most_about_one_second(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(3.3)
        kill_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=5)
    finally:
        if child.poll() is None:
            child.kill()
    recs = list(read_log(path))
    assert len(recs) > 50  # ~3 s at up to 100 Hz (less on a busy machine), minus the lost tail
    idx = [r.data["i"] for r in recs]
    assert idx == list(range(len(idx)))  # nothing lost in the middle, in order
    lost_s = (kill_ns - recs[-1].log_time_ns) / 1e9
    # flushed at least once a second; allow scheduling noise on a shared machine
    assert 0.0 <= lost_s <= 1.5, lost_s


def test_garbage_inputs(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        list(read_log(junk))
    with pytest.raises(ValueError, match="cannot write flight log"):
        FlightLog(tmp_path / "no" / "such" / "dir" / "f.mcap")
    with pytest.raises(ValueError, match="flush interval"):
        FlightLog(tmp_path / "x.mcap", flush_interval_s=0.0)
    with FlightLog(tmp_path / "y.mcap", background_flush=False) as log:
        with pytest.raises(ValueError, match="start with '/'"):
            log.log("poses", {}, 0)
    with pytest.raises(ValueError, match="closed"):
        log.log("/poses", {}, 0)


def test_truncated_file_reads_to_last_complete_chunk(tmp_path):
    path = tmp_path / "t.mcap"
    log = FlightLog(path, background_flush=False)
    for i in range(10):
        log.log("/plan", {"i": i}, i)
    log.flush()
    size1 = path.stat().st_size
    for i in range(10, 20):
        log.log("/plan", {"i": i}, i)
    log.flush()
    size2 = path.stat().st_size
    log.close()
    data = path.read_bytes()[: (size1 + size2) // 2]  # cut inside the second chunk
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data)
    assert [r.data["i"] for r in read_log(cut)] == list(range(10))


def test_encode_json_handles_numpy_and_nonfinite():
    assert encode_json({"a": np.float32(1.5), "b": np.arange(3), "c": float("inf")}) == (
        b'{"a":1.5,"b":[0,1,2],"c":null}'
    )
