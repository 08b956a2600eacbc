"""Hostile files (issue 14, finding 6): the flight log writer and the signing-key readers.

- The log writer overwrites only its own earlier logs: a symlink at the log path is not followed,
  and an existing file that is not a wary log (another program's file, another MCAP writer's
  log, a file with other hard links, a FIFO) is refused in one line and left as it was.
- Every key reader (the companion's, the SITL's, and so every CLI path: ``--sign-key``,
  ``signing_key_file``, ``--provision-key``) reads at most a few kilobytes of a regular file:
  ``/dev/zero`` or a FIFO is one clear error (it was a MemoryError traceback, or a hang), and a
  key readable by other users is warned about through ``logging`` wherever it is read.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import pytest
from mcap.writer import Writer

from companion.errors import InputError
from companion.flightlog import FlightLog, is_own_log, read_log, recover_log
from companion.mavlink.signing import load_key_file, make_key_file
from sitl.errors import SitlError
from sitl.signing import load_key
from tools.cli import main

PRECIOUS = b"precious: not a flight log\n" * 10


def _write_log(path: Path, n: int = 3) -> None:
    with FlightLog(path, background_flush=False) as log:
        for i in range(n):
            log.log("/events", {"i": i}, 1_000 + i)


# -- the flight log writer -------------------------------------------------------------------------


def test_log_writer_does_not_follow_a_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    link = tmp_path / "flight.mcap"
    link.symlink_to(victim)
    with pytest.raises(InputError, match=r"flight\.mcap: is a symbolic link; not followed"):
        FlightLog(link)
    assert victim.read_bytes() == PRECIOUS
    dangling = tmp_path / "dangling.mcap"
    dangling.symlink_to(tmp_path / "created-elsewhere.mcap")
    with pytest.raises(InputError, match="symbolic link"):
        FlightLog(dangling)
    assert not (tmp_path / "created-elsewhere.mcap").exists()
    # a symlink to an earlier wary log is not followed either (nor moved aside as "unfinished")
    own = tmp_path / "own.mcap"
    _write_log(own)
    (tmp_path / "to-own.mcap").symlink_to(own)
    with pytest.raises(InputError, match="symbolic link"):
        FlightLog(tmp_path / "to-own.mcap")
    assert len(list(read_log(own))) == 3


def test_log_writer_refuses_a_file_that_is_not_its_own(tmp_path):
    other = tmp_path / "notes.mcap"
    other.write_bytes(PRECIOUS)
    with pytest.raises(InputError, match=rf"exists and is not a wary flight log \({len(PRECIOUS)}"):
        FlightLog(other)
    assert other.read_bytes() == PRECIOUS
    foreign = tmp_path / "foreign.mcap"  # a finished MCAP file another program wrote
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="rosbag2")
        w.finish()
    before = foreign.read_bytes()
    with pytest.raises(InputError, match="not a wary flight log"):
        FlightLog(foreign)
    assert foreign.read_bytes() == before


def test_log_writer_refuses_hard_links_and_fifos_without_blocking(tmp_path):
    own = tmp_path / "own.mcap"
    _write_log(own)
    os.link(own, tmp_path / "second-name.mcap")
    with pytest.raises(InputError, match="has 2 hard links"):
        FlightLog(own)
    assert len(list(read_log(tmp_path / "second-name.mcap"))) == 3
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    with pytest.raises(InputError, match="is not a regular file"):
        FlightLog(fifo)
    assert time.monotonic() - t0 < 1.0


def test_log_writer_overwrites_its_own_earlier_log_and_an_empty_file(tmp_path):
    path = tmp_path / "flight.mcap"
    _write_log(path, 5)
    assert is_own_log(path.read_bytes()[:256])
    _write_log(path, 2)  # the next flight at the same path (the shipped default)
    assert [r.data["i"] for r in read_log(path)] == [0, 1]
    empty = tmp_path / "empty.mcap"
    empty.touch()
    _write_log(empty, 1)
    assert len(list(read_log(empty))) == 1
    # recover_log writes through the same door: its own output again, never a symlink
    out = tmp_path / "rec.mcap"
    assert recover_log(path, out).messages == 2
    assert recover_log(path, out).messages == 2
    (tmp_path / "rec-link.mcap").symlink_to(tmp_path / "victim.txt")
    with pytest.raises(InputError, match="symbolic link"):
        recover_log(path, tmp_path / "rec-link.mcap")
    assert not (tmp_path / "victim.txt").exists()


def test_companion_cli_refuses_a_log_path_that_is_a_symlink_in_one_line(tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    (tmp_path / "flight.mcap").symlink_to(victim)
    argv = ["companion", "--config", "demo", "--mavlink", "udpin:127.0.0.1:9",
            "--log", str(tmp_path / "flight.mcap"), "--allow-unsigned"]  # fmt: skip
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    # (--allow-unsigned: the demo config requires signing; its warning is a line of its own)
    lines = [x for x in err.splitlines() if "MAVLink is unsigned" not in x]
    assert rc == 2 and len(lines) == 1 and "symbolic link" in lines[0], err
    assert victim.read_bytes() == PRECIOUS


# -- signing key files -----------------------------------------------------------------------------

READERS = [(load_key_file, InputError), (load_key, SitlError)]
IDS = ["companion", "sitl"]


@pytest.mark.parametrize("load,error", READERS, ids=IDS)
def test_key_readers_refuse_dev_zero_and_big_files_without_reading_them(load, error, tmp_path):
    t0 = time.monotonic()
    with pytest.raises(error, match=r"/dev/zero: not a regular file"):
        load("/dev/zero")
    big = tmp_path / "big.key"
    with open(big, "wb") as f:
        f.truncate(1 << 30)  # 1 GiB, sparse: read whole, it was a 1 GiB allocation
    with pytest.raises(error, match=r"big\.key: .*4096 bytes"):
        load(big)
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo)
    with pytest.raises(error, match="not a regular file"):
        load(fifo)  # never waits for a writer
    assert time.monotonic() - t0 < 2.0


@pytest.mark.parametrize("load,error", READERS, ids=IDS)
def test_key_readers_warn_about_a_key_others_can_read(load, error, tmp_path, caplog):
    key = tmp_path / "k.key"
    make_key_file(key)
    with caplog.at_level(logging.WARNING):
        load(key)
    assert not caplog.records  # 0600: quiet
    key.chmod(0o640)
    with caplog.at_level(logging.WARNING):
        assert len(load(key)) == 32
    (rec,) = caplog.records
    assert rec.levelno == logging.WARNING
    assert "accessible by other users (mode 0640)" in rec.getMessage()
    assert f"chmod 600 {key}" in rec.getMessage()


@pytest.mark.parametrize(
    "argv",
    [
        ["sitl", "--mavlink", "udpin:127.0.0.1:9", "--sign-key", "/dev/zero"],
        ["companion", "--config", "demo", "--sign-key", "/dev/zero"],
        ["companion", "--provision-key", "/dev/zero", "--mavlink", "udpout:127.0.0.1:9"],
    ],
    ids=["sitl", "companion", "provision"],
)
def test_every_cli_path_refuses_dev_zero_as_a_key_in_one_line(argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "/dev/zero: not a regular file" in err and "Traceback" not in err, err
