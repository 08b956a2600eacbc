"""``wary sitl``: bad flags and files give one clear line and exit 2; a short run reports status."""

from __future__ import annotations

import json

import pytest

from sitl.testing import free_udp_port
from tools.cli import main


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["sitl", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--mavlink", "tcp:127.0.0.1:5760"], "MAVLink URL"),
        (["--mavlink", "udpin:127.0.0.1:notaport"], "not a number"),
        (["--sign-key", "/nonexistent/key"], "signing key"),
        (["--disturbance", "tornado"], "unknown disturbance"),
        (["--disturbance", "overload:0.5"], "> 1"),
        (["--start=9,9,9"], "outside the geofence"),
        (["--start=1,2"], "three"),
        (["--start=nan,0,0"], "finite"),
        (["--geofence", "1,0,0,1,0,1"], "lo < hi"),
        (["--geofence", "a,b"], "xmin"),
        (["--speedup", "0"], "speedup"),
        (["--failsafe-land-after", "-1"], "positive"),
        (["--vehicle", "/nonexistent/vehicle.toml"], "vehicle"),
    ],
)
def test_sitl_cli_garbage(capsys, argv, match):
    rc, out, err = _run(capsys, "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wary sitl: error:"), err
    assert match in lines[0]


def test_sitl_cli_bad_key_file_content(capsys, tmp_path):
    key = tmp_path / "k"
    key.write_text("not hex at all")
    rc, _, err = _run(
        capsys, "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--sign-key", str(key)
    )
    assert rc == 2 and "64 hex characters" in err


@pytest.mark.network
def test_sitl_cli_short_run_prints_status_and_counters(capsys, tmp_path):
    key = tmp_path / "k"
    key.write_text("ab" * 32)
    rc, out, err = _run(
        capsys,
        "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
        "--duration", "2", "--speedup", "20", "--disturbance", "gusts", "--sign-key", str(key),
    )  # fmt: skip
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert "gusts" in lines[0] and "(signed)" in lines[0]
    status = [line for line in lines if line.startswith("t=")]
    assert status and "mode=HOLD" in status[0] and "armed=no" in status[0]
    counters = json.loads(lines[-1].split("counters ", 1)[1])
    assert counters["bound_violations"] == 0
    assert "stopped at t=" in out


def test_sitl_cli_refuses_calibration_for_other_limits(capsys, tmp_path):
    from calibration.vehicle import BUILTIN_DIR

    text = (BUILTIN_DIR / "paper-crazyflie.toml").read_text()
    other = tmp_path / "other.toml"
    other.write_text(text.replace("tilt_max_rad = 0.1", "tilt_max_rad = 0.2"))
    rc, _, err = _run(
        capsys, "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--vehicle", str(other)
    )
    assert rc == 2 and err.startswith("wary sitl: error:") and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    rc, _, err = _run(
        capsys, "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--calibration", str(bad)
    )
    assert rc == 2 and err.startswith("wary sitl: error:") and len(err.strip().splitlines()) == 1


@pytest.mark.network
def test_sigint_stops_cleanly_even_when_started_with_sigint_ignored():
    """A process started in the background of a non-interactive shell (``cmd &``, some CI
    runners) inherits SIGINT ignored; the documented clean stop must still work."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    url = f"udpin:127.0.0.1:{free_udp_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "sitl", "--mavlink", url],
        env=dict(os.environ, PYTHONPATH=str(repo)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the banner: it is up (and past the CLI's setup)
        assert first.strip(), proc.stderr.read() if proc.stderr else ""
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    counters = json.loads(out.strip().splitlines()[-1].split("counters ", 1)[1])
    assert counters["bound_violations"] == 0
