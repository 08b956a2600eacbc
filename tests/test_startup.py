"""Start-up and logging of the ``wary`` commands (issue 15, items 4).

- ``wary --help``, ``wary companion --help`` and a usage error import none of the heavy modules
  (numba, scipy, zenoh, pymavlink, filterpy, matplotlib): checked in ``sys.modules`` of a fresh
  interpreter, not timed (docs/bench.md has the timings);
- ``--log-level`` on ``wary`` and every subcommand: a bad value is argparse's one-line usage error
  (exit 2), a level filters what reaches stderr;
- log lines are one line a record, ``LEVEL logger: message``, no control characters, a timestamp
  only at a terminal, the syslog priority when stderr is the journal (tools/logsetup.py).
"""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tools import logsetup
from tools.cli import SUBCOMMANDS, main

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "scipy", "zenoh", "pymavlink", "filterpy", "matplotlib", "mavsdk", "mcap")

# run main(argv) in a fresh interpreter; print its exit code and the heavy modules it imported
_PROBE = """
import json, sys
from tools.cli import main
try:
    rc = main(json.loads(sys.argv[1]))
except SystemExit as exc:
    rc = exc.code
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(sys.argv[2])))
print(json.dumps({"rc": rc, "heavy": heavy}), file=sys.__stdout__)
"""


def _probe(argv: list[str]) -> tuple[dict[str, object], str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("JOURNAL_STREAM", None)
    r = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(argv), json.dumps(HEAVY)],
        capture_output=True, text=True, cwd=REPO, env=env, timeout=60,
    )  # fmt: skip
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def test_importing_the_cli_imports_nothing_heavy() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    code = (
        "import json, sys; import tools.cli, companion.cli, tools.logsetup; "
        f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                       env=env, timeout=60, check=True)  # fmt: skip
    assert json.loads(r.stdout) == []


@pytest.mark.parametrize(
    ("argv", "rc"),
    [(["--help"], 0), (["companion", "--help"], 0), (["companion"], 2),
     (["companion", "--log-level", "LOUD"], 2), (["companion", "--foxglove", "x"], 2)],
)  # fmt: skip
def test_help_and_usage_errors_exit_without_heavy_imports(argv: list[str], rc: int) -> None:
    got, err = _probe(argv)
    assert got["rc"] == rc, err
    assert got["heavy"] == [], f"{argv} imported {got['heavy']}"
    if rc == 2:
        lines = err.strip().splitlines()
        assert lines[-1].startswith("wary companion: error: "), err
        assert len([s for s in lines if "error" in s]) == 1, err


def test_companion_without_config_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["companion"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.strip().splitlines() == [
        "wary companion: error: --config FILE is required (or --make-key FILE)"
    ]


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_subcommand_refuses_a_bad_log_level(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main([name, "--log-level", "LOUD"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2
    assert err[-1] == (f"wary {name}: error: argument --log-level: log level must be one of "
                       "DEBUG, INFO, WARNING, ERROR, got 'LOUD'")  # fmt: skip


@pytest.mark.parametrize("argv", [["--log-level", "verbose"], ["--log-level=3", "companion"]])
def test_wary_refuses_a_bad_log_level_before_the_command(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "wary: error: argument --log-level: log level must be one of" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "shown"),
    [([], True), (["--log-level", "warning"], False), (["--log-level=DEBUG"], True)],
)
def test_log_level_filters_what_reaches_stderr(
    argv: list[str], shown: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--make-key`` says what it wrote at INFO: shown by default, not from WARNING up."""
    for where, args in (("after", ["companion", *argv]), ("before", [*argv, "companion"])):
        key = tmp_path / f"{where}.key"
        assert main([*args, "--make-key", str(key)]) == 0
        out, err = capsys.readouterr()
        assert out == "" and len(key.read_text().strip()) == 64
        if shown:
            (line,) = err.strip().splitlines()
            head = f"INFO companion.cli: wrote a new MAVLink 2 signing key to {key} "
            assert line.startswith(head), line
        else:
            assert err == ""


def _record(msg: str, level: int = logging.WARNING, exc: bool = False) -> logging.LogRecord:
    info = None
    if exc:
        try:
            raise ValueError("bad\nvalue")
        except ValueError:
            info = sys.exc_info()
    return logging.LogRecord("wary.test", level, __file__, 1, msg, None, info)


def test_a_record_is_one_line_without_control_characters() -> None:
    fmt = logsetup.OneLineFormatter(timestamps=False, journal_priority=False)
    hostile = "pose from \x1b[31mred\x1b[0m\r\nsecond line\x00 \x9b2J\tok é"
    line = fmt.format(_record(hostile))
    assert line == (
        "WARNING wary.test: pose from \\x1b[31mred\\x1b[0m | second line\\x00 \\x9b2J\tok é"
    )
    tb = fmt.format(_record("it failed", logging.ERROR, exc=True))
    assert "\n" not in tb and tb.startswith("ERROR wary.test: it failed | Traceback")
    assert tb.endswith("ValueError: bad | value")


def test_timestamps_only_at_a_terminal_without_journal(tmp_path: Path) -> None:
    with open(tmp_path / "plain", "w") as plain:  # a file, a pipe: journald or a supervisor
        assert not logsetup.wants_timestamps(plain, {})
    tty = _FakeTty()
    assert logsetup.wants_timestamps(tty, {})
    assert not logsetup.wants_timestamps(tty, {"JOURNAL_STREAM": "8:1234"})
    stamped = logsetup.OneLineFormatter(timestamps=True, journal_priority=False)
    line = stamped.format(_record("hello", logging.INFO))
    date, clock, rest = line.split(" ", 2)
    assert len(date) == 10 and len(clock) == 12 and rest == "INFO wary.test: hello"


class _FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_journal_priority_when_stderr_is_the_journal(tmp_path: Path) -> None:
    with open(tmp_path / "journal", "w") as stream, open(tmp_path / "other", "w") as other:
        st = os.fstat(stream.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert logsetup.stderr_is_journal(stream, env)
        assert not logsetup.stderr_is_journal(other, env)  # inherited, but stderr moved on
        assert not logsetup.stderr_is_journal(stream, {"JOURNAL_STREAM": "garbage"})
        assert not logsetup.stderr_is_journal(io.StringIO(), env)
    fmt = logsetup.OneLineFormatter(timestamps=False, journal_priority=True)
    got = [fmt.format(_record("m", lv)) for lv in (logging.DEBUG, logging.INFO, logging.WARNING,
                                                   logging.ERROR)]  # fmt: skip
    assert got == ["<7>DEBUG wary.test: m", "<6>INFO wary.test: m", "<4>WARNING wary.test: m",
                   "<3>ERROR wary.test: m"]  # fmt: skip


def test_configure_replaces_its_handler_and_writes_to_the_current_stderr(
    capsys: pytest.CaptureFixture[str],
) -> None:
    root = logging.getLogger()
    logsetup.configure("INFO", env={})
    logsetup.configure("debug", env={})
    ours = [h for h in root.handlers if isinstance(h, logsetup._StderrHandler)]
    assert len(ours) == 1 and root.level == logging.DEBUG
    logging.getLogger("wary.test").debug("x = %d", 3)
    assert capsys.readouterr().err == "DEBUG wary.test: x = 3\n"
    logsetup.unconfigure()
    assert not any(isinstance(h, logsetup._StderrHandler) for h in root.handlers)
    assert root.level == logging.WARNING
    logging.getLogger("wary.test").info("not shown")
    assert capsys.readouterr().err == ""


def test_companion_cli_config_dir_is_the_configs() -> None:
    from companion import cli
    from companion.config import CONFIG_DIR

    assert cli.CONFIG_DIR == CONFIG_DIR and (CONFIG_DIR / "demo.toml").is_file()


def test_mavsdk_is_a_test_dependency_only() -> None:
    """Only tests talk MAVSDK (to check the SITL against a real ground-side stack)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = [d.split(">")[0].split("=")[0].strip() for d in project["dependencies"]]
    assert "mavsdk" not in names
    assert any(d.startswith("mavsdk") for d in project["optional-dependencies"]["test"])
    shipped = [p for pkg in ("companion", "sitl", "calibration", "tools", "frames")
               for p in (REPO / pkg).rglob("*.py") if "mavsdk" in p.read_text()]  # fmt: skip
    imports = [p for p in shipped if "import mavsdk" in p.read_text()
               or "from mavsdk" in p.read_text()]  # fmt: skip
    assert imports == []
