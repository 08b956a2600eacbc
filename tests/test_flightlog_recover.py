"""A killed daemon's flight log: kept aside when the restarted daemon opens the same path, and
rewritten as a finished MCAP file (``recover_log``, ``wary companion --recover-log``); garbage is
a clear error.  (The real kill is in tests/test_crash_restart.py.)"""

from __future__ import annotations

import time

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from companion.errors import InputError
from companion.flightlog import FlightLog, preserve_unfinished, read_log, recover_log


def _cut_log(path, n: int = 300):
    """A log as a killed writer leaves it: chunks flushed, no summary, a torn tail."""
    log = FlightLog(path, background_flush=False)
    for i in range(n):
        log.log("/telemetry", {"i": i, "p": [0.1 * i, 0.0, 1.5]}, time.time_ns())
        if i % 100 == 99:
            log.flush()
    log.flush()  # the last second's chunk reached the OS; the writer never finishes
    data = path.read_bytes()
    path.write_bytes(data + b"\x05\x00\x00")  # half a record: the write in progress
    return n


def test_recover_log_rewrites_a_cut_log_that_every_reader_opens(tmp_path):
    src = tmp_path / "killed.mcap"
    n = _cut_log(src)
    with open(src, "rb") as f, pytest.raises(McapError):
        sum(1 for _ in make_reader(f).iter_messages())
    dst = tmp_path / "fixed.mcap"
    info = recover_log(src, dst)
    assert not info.was_finished and info.messages == n == len(list(read_log(src)))
    with open(dst, "rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, m.sequence) for _, ch, m in r.iter_messages()]
        assert r.get_summary().statistics.message_count == n
    assert msgs == [("/telemetry", i) for i in range(n)]  # order, topics and sequence kept
    assert [x.data["i"] for x in read_log(dst)] == list(range(n))
    # a finished log goes through unchanged in content
    again = recover_log(dst, tmp_path / "again.mcap")
    assert again.was_finished and again.messages == n


def test_recover_log_garbage_is_a_clear_error(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputError, match="not an MCAP file"):
        recover_log(junk, tmp_path / "out.mcap")
    with pytest.raises(InputError, match="cannot read flight log"):
        recover_log(tmp_path / "absent.mcap", tmp_path / "out.mcap")
    src = tmp_path / "k.mcap"
    _cut_log(src, 10)
    with pytest.raises(InputError, match="is the source"):
        recover_log(src, src)
    with pytest.raises(InputError, match="cannot write"):
        recover_log(src, tmp_path / "no" / "dir" / "out.mcap")


def test_restarted_writer_keeps_an_unfinished_log_and_overwrites_a_finished_one(tmp_path):
    path = tmp_path / "wary-flight.mcap"
    _cut_log(path, 50)
    size = path.stat().st_size
    with FlightLog(path) as log:  # the restarted daemon, same path
        kept = log.preserved
        log.log("/events", {"text": "restarted"}, time.time_ns())
    assert kept is not None and kept.name.startswith("wary-flight.unfinished-")
    assert kept.stat().st_size == size and len(list(read_log(kept))) == 50
    assert [r.data["text"] for r in read_log(path)] == ["restarted"]
    # a finished log is simply overwritten, as before; non-MCAP files and absent paths: untouched
    with FlightLog(path) as log:
        assert log.preserved is None
    other = tmp_path / "notes.mcap"
    other.write_bytes(b"hello")
    assert preserve_unfinished(other) is None and other.read_bytes() == b"hello"
    assert preserve_unfinished(tmp_path / "absent.mcap") is None


def test_cli_recover_log(tmp_path, capsys):
    from tools.cli import main

    src = tmp_path / "killed.mcap"
    n = _cut_log(src, 120)
    assert main(["companion", "--recover-log", str(src)]) == 0
    out = capsys.readouterr().out
    assert f"(cut short): {n} messages" in out
    with open(tmp_path / "killed.recovered.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == n
    bad = tmp_path / "bad.mcap"
    bad.write_text("garbage")
    assert main(["companion", "--recover-log", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and len(err.strip().splitlines()) == 1
