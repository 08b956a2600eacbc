"""Where a study runs changes nothing but wall times (issue 20, items 1-2: ``tools/backend.py``).

The same ``wary eval --monte-carlo 3`` on the local process pool and as Dask tasks on a real
``distributed.LocalCluster`` (two worker processes on 127.0.0.1) gives the same JSON, wall
times aside.  A Dask task carries its walk file's bytes (a worker needs no shared file system)
and refuses to fly on a worker whose calibration artifact is not the client's.  Without Dask, or
with a scheduler that does not answer, the command says so in one line (exit 2).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

from companion.errors import InputError
from tools.backend import install_digests, job_files, remote_call
from tools.cli import main as wary_main
from tools.evaluate import EvalSettings
from tools.study import Job, _run_job

STUDY = ["eval", "--monte-carlo", "3", "--seed", "5", "--workers", "2", "--json", "mc.json"]


def _wary(args: list[str], cwd: Path, timeout_s: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout_s)  # fmt: skip


def _without_wall_times(obj: Any) -> Any:
    """The JSON but its wall-clock fields and the command line (it names the backend)."""
    if isinstance(obj, dict):
        return {k: _without_wall_times(v) for k, v in obj.items()
                if k not in ("wall_s", "flight_wall_s", "command", "realtime_factor", "warmup_s")
                and not k.endswith("_ms")}  # fmt: skip
    if isinstance(obj, list):
        return [_without_wall_times(v) for v in obj]
    return obj


@pytest.mark.slow
@pytest.mark.network
def test_dask_and_the_local_pool_give_the_same_study(tmp_path: Path) -> None:
    local_dir, dask_dir = tmp_path / "local", tmp_path / "dask"
    local_dir.mkdir()
    dask_dir.mkdir()
    local = _wary([*STUDY, "--quiet"], local_dir)
    dask = _wary([*STUDY, "--quiet", "--backend", "dask"], dask_dir)
    assert local.returncode in (0, 1), local.stderr[-800:]
    assert dask.returncode in (0, 1), dask.stderr[-800:]
    a = json.loads((local_dir / "mc.json").read_text())
    b = json.loads((dask_dir / "mc.json").read_text())
    assert b["command"].endswith("--backend dask")
    assert (a["runs"], a["violation_runs"]) == (b["runs"], b["violation_runs"])
    assert a["runs"] == 3 and all(r["sim_s"] > 3.0 and r["plans"] > 5 for r in b["rows"])
    assert [r["trial"] for r in a["rows"]] == [r["trial"] for r in b["rows"]]
    for ra, rb in zip(a["rows"], b["rows"], strict=True):  # every flight to the last bit
        assert _without_wall_times(ra) == _without_wall_times(rb)
    assert _without_wall_times(a) == _without_wall_times(b)
    # both wrote their checkpoint beside --json, one line per flight
    for d in (local_dir, dask_dir):
        assert len((d / "mc.flights.jsonl").read_text().splitlines()) == 1 + 3


@pytest.fixture
def dask_scheduler(tmp_path: Path) -> Any:
    """A real ``dask scheduler`` and ``dask worker`` (1 process) on 127.0.0.1, the worker in
    a directory of its own; the scheduler's address."""
    dask = Path(sys.executable).with_name("dask")
    info = tmp_path / "scheduler.json"
    where = tmp_path / "worker-cwd"
    where.mkdir()
    http = ["--dashboard-address", "127.0.0.1:0", "--host", "127.0.0.1"]
    procs = [subprocess.Popen([dask, "scheduler", "--port", "0", "--scheduler-file", info, *http],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]  # fmt: skip
    try:
        t0 = time.monotonic()
        while not info.exists() and time.monotonic() - t0 < 30.0:
            time.sleep(0.1)
        procs.append(subprocess.Popen([dask, "worker", "--scheduler-file", info, "--nworkers",
                                       "1", "--nthreads", "1", *http], cwd=where,
                                      env={**os.environ, "TMPDIR": str(where)},
                                      stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))  # fmt: skip
        yield json.loads(info.read_text())["address"]
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)


@pytest.mark.slow
@pytest.mark.network
def test_a_running_scheduler_flies_a_walk_study_from_the_tasks_bytes(
    tmp_path: Path, shared_data: Path, dask_scheduler: str
) -> None:
    """``--scheduler``: the walk is named relative to the client's directory, which the
    workers (started elsewhere) do not share; the task's bytes are all they have."""
    study = ["eval", "--scenario", "pilot-room", "--walks", "sylvia_diagonal.bag", "--methods",
             "fixed:10", "--out", "out", "--quiet"]  # fmt: skip
    runs = {}
    for name, extra in (("local", []), ("dask", ["--backend", "dask", "--scheduler",
                                                 dask_scheduler])):  # fmt: skip
        d = tmp_path / name
        d.mkdir()
        shutil.copy(shared_data / "pilot_walks_same_room" / "sylvia_diagonal.bag", d)
        proc = _wary([*study, *extra], d)
        assert proc.returncode == 0, proc.stderr[-800:]
        runs[name] = json.loads((d / "out" / "metrics.json").read_text())
    assert runs["dask"][0]["walk"] == "sylvia_diagonal.bag" and runs["dask"][0]["plans"] > 5
    assert _without_wall_times(runs["dask"]) == _without_wall_times(runs["local"])


@pytest.mark.slow
def test_a_dask_task_carries_its_walk_file(
    tmp_path: Path, shared_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker's side of a task, here: its walk file exists only in the task's bytes."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the worker writes them
    walk = tmp_path / "sylvia_diagonal.bag"
    shutil.copy(shared_data / "pilot_walks_same_room" / walk.name, walk)
    job = Job("pilot-room", "pilot-room", walk.name, str(walk), 0, "fixed:10", EvalSettings())
    files = job_files(job)
    assert files == {"walk_spec": {walk.name: walk.read_bytes()}}
    expected = _run_job(job)
    walk.unlink()  # no shared file system: the worker has only what the task carries
    got = remote_call(_run_job, job, files, install_digests())
    assert list(tmp_path.glob("wary-dask-files/*/sylvia_diagonal.bag"))
    assert got["walk"] == walk.name and got["sim_s"] > 3.0 and got["plans"] > 5
    for k in ("min_distance_m", "travel_time_s", "violations", "plans", "fallbacks", "notes"):
        assert got[k] == expected[k], k


def test_a_worker_with_another_calibration_refuses_the_task() -> None:
    digests = {**install_digests(), "calibration artifact": "0" * 64}
    job = Job("x", "paper-room", "w", "generate:straight", 0, "infer", EvalSettings())
    with pytest.raises(InputError, match="calibration artifact .* is not the client's"):
        remote_call(_run_job, job, {}, digests)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.network
def test_an_unreachable_scheduler_is_one_line(tmp_path: Path) -> None:
    port = _closed_port()
    t0 = time.monotonic()
    proc = _wary([*STUDY, "--quiet", "--backend", "dask", "--scheduler",
                  f"tcp://127.0.0.1:{port}"], tmp_path, timeout_s=60)  # fmt: skip
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert err == (f"wary eval: error: --scheduler tcp://127.0.0.1:{port}: no Dask scheduler "
                   "answered within 5 s (OSError)")  # fmt: skip
    assert time.monotonic() - t0 < 30.0
    assert not (tmp_path / "mc.json").exists()


def test_without_dask_the_backend_says_how_to_install_it(tmp_path: Path) -> None:
    code = ("import sys; sys.modules['distributed'] = None; from tools.cli import main; "
            f"sys.exit(main({[*STUDY, '--backend', 'dask']!r}))")  # fmt: skip
    env = {**os.environ}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("wary eval: error: --backend dask needs Dask: pip install "
                                   "'wary[cluster]' (dask[distributed])")  # fmt: skip
    assert not (tmp_path / "mc.flights.jsonl").exists()  # refused before the study started


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--scheduler", "tcp://127.0.0.1:8786"], "--scheduler is for --backend dask"),
        (["--backend", "dask", "--scheduler", "127.0.0.1:8786"], "expected tcp://HOST:PORT"),
        (["--backend", "dask", "--scheduler", "tcp://h:port"], "expected tcp://HOST:PORT"),
        (["--backend", "dask", "--workers", "0"], "--workers must be at least 1"),
    ],
)
def test_bad_backend_flags_are_one_line(argv: list[str], message: str, capsys: Any) -> None:
    assert wary_main(["eval", "--monte-carlo", "2", "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wary eval: error:") and message in err and "\n" not in err


def test_one_flight_refuses_the_study_flags(capsys: Any) -> None:
    assert wary_main(["eval", "--walk", "generate:straight", "--backend", "dask"]) == 2
    assert "for a study" in capsys.readouterr().err
