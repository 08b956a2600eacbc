"""A study killed part way resumes to the same results (issue 20, item 3: ``tools/checkpoint.py``).

The real command in subprocesses: ``wary eval --monte-carlo 4`` on one worker, SIGKILLed once
its checkpoint holds a flight, then ``--resume`` of the same command; its JSON is compared with
an uninterrupted run's (flown at the same time, on the other core), wall times aside.  Then the
checkpoint is damaged in the ways a kill can (an unfinished last line: flown again) and cannot
(a garbled or forged line, another study's settings: refused with one line, exit 2, no flight).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

N_FLIGHTS = 4
STUDY = ["eval", "--monte-carlo", str(N_FLIGHTS), "--seed", "11", "--workers", "1",
         "--json", "mc.json"]  # fmt: skip
CHECKPOINT = "mc.flights.jsonl"
KILL_DEADLINE_S = 60.0


def _wary(args: list[str], cwd: Path, **kw: Any) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "tools.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kw)  # fmt: skip


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _without_wall_times(obj: Any) -> Any:
    """The JSON but its wall-clock fields (``wall_s``, ``flight_wall_s``, ``*_ms``)."""
    if isinstance(obj, dict):
        return {k: _without_wall_times(v) for k, v in obj.items()
                if k not in ("wall_s", "flight_wall_s") and not k.endswith("_ms")}  # fmt: skip
    if isinstance(obj, list):
        return [_without_wall_times(v) for v in obj]
    return obj


def _kill_after_first_flight(cwd: Path) -> int:
    """Start the study in ``cwd``, SIGKILL it once its checkpoint holds a flight; the flights
    it holds then."""
    victim = _wary([*STUDY, "--quiet"], cwd, start_new_session=True)
    t0 = time.monotonic()
    try:
        while len(_lines(cwd / CHECKPOINT)) < 2:  # the header and one flight
            if victim.poll() is not None or time.monotonic() - t0 > KILL_DEADLINE_S:
                raise AssertionError(f"no flight checkpointed: {victim.communicate()[1][-500:]}")
            time.sleep(0.05)
        os.killpg(victim.pid, signal.SIGKILL)
    finally:
        victim.wait()
    assert victim.returncode == -signal.SIGKILL
    return len(_lines(cwd / CHECKPOINT)) - 1


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """An uninterrupted run (``ref``) beside one killed and resumed (``resumed``)."""
    ref_dir, run_dir = tmp_path_factory.mktemp("ref"), tmp_path_factory.mktemp("resumed")
    ref = _wary(STUDY, ref_dir)
    killed_with = _kill_after_first_flight(run_dir)
    resumed = _wary([*STUDY, "--resume", "."], run_dir)
    out, err = resumed.communicate(timeout=240)
    ref_err = ref.communicate(timeout=240)[1]
    assert ref.returncode in (0, 1), ref_err[-800:]
    assert resumed.returncode in (0, 1), err[-800:]
    return {"ref_dir": ref_dir, "run_dir": run_dir, "killed_with": killed_with,
            "stdout": out, "stderr": err}  # fmt: skip


@pytest.mark.slow
def test_a_killed_study_resumes_to_the_same_json(studies: dict[str, Any]) -> None:
    k = studies["killed_with"]
    assert 1 <= k < N_FLIGHTS  # killed part way, with at least one flight written
    ref = json.loads((studies["ref_dir"] / "mc.json").read_text())
    got = json.loads((studies["run_dir"] / "mc.json").read_text())
    assert got["runs"] == ref["runs"] == N_FLIGHTS
    assert [r["trial"]["index"] for r in got["rows"]] == list(range(N_FLIGHTS))
    assert all(r["sim_s"] > 3.0 for r in got["rows"])  # real flights
    assert got["command"] == ref["command"] and "--resume" not in got["command"]
    assert _without_wall_times(got) == _without_wall_times(ref)
    # the resumed run flew only what was missing: one line per flight, each flight once
    lines = _lines(studies["run_dir"] / CHECKPOINT)
    assert len(lines) == 1 + N_FLIGHTS
    assert sorted(json.loads(x)["i"] for x in lines[1:]) == list(range(N_FLIGHTS))
    assert f"resuming: {k} of {N_FLIGHTS} flights already done" in studies["stderr"]
    # the progress bar started at what was done and ended at the total
    bar = studies["stderr"]
    assert f"{k}/{N_FLIGHTS} [" in bar and f"{N_FLIGHTS}/{N_FLIGHTS} [" in bar


def _resume(run_dir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    argv = [sys.executable, "-m", "tools.cli", *STUDY, "--resume", ".", *extra]
    return subprocess.run(argv, cwd=run_dir, env=env, capture_output=True, text=True, timeout=120)


def _damaged_copy(studies: dict[str, Any], tmp_path: Path, edit: Any) -> Path:
    lines = _lines(studies["run_dir"] / CHECKPOINT)
    (tmp_path / CHECKPOINT).write_text(edit(lines))
    return tmp_path


def _one_line_error(proc: subprocess.CompletedProcess[str], *words: str) -> None:
    assert proc.returncode == 2, proc.stderr[-800:]
    err = proc.stderr.strip()
    assert err.startswith("wary eval: error: --resume") and "\n" not in err, err
    for w in words:
        assert w in err, err


@pytest.mark.slow
def test_a_garbled_or_forged_middle_line_is_refused(
    studies: dict[str, Any], tmp_path: Path
) -> None:
    def garble(lines: list[str]) -> str:
        return "\n".join([lines[0], lines[1][: len(lines[1]) // 2], *lines[2:]]) + "\n"

    def forge(lines: list[str]) -> str:  # a closer approach written into flight 1's result
        rec = json.loads(lines[2])
        rec["result"]["min_distance_m"] = 0.01
        return "\n".join([lines[0], lines[1], json.dumps(rec), *lines[3:]]) + "\n"

    _one_line_error(_resume(_damaged_copy(studies, tmp_path, garble)), "line 2", "not JSON")
    _one_line_error(_resume(_damaged_copy(studies, tmp_path, forge)), "line 3", "checksum")
    assert not (tmp_path / "mc.json").exists()  # refused before any flight


@pytest.mark.slow
def test_another_study_is_refused(studies: dict[str, Any], tmp_path: Path) -> None:
    d = _damaged_copy(studies, tmp_path, lambda lines: "\n".join(lines) + "\n")
    _one_line_error(_resume(d, "--preset", "cautious"), "different study")
    _one_line_error(_resume(d, "--drop-prob", "0.1"), "different study")
    assert not (tmp_path / "mc.json").exists()


@pytest.mark.slow
def test_an_unfinished_last_line_is_flown_again(studies: dict[str, Any], tmp_path: Path) -> None:
    def cut(lines: list[str]) -> str:  # a kill in the middle of writing the last flight's line
        return "\n".join(lines[:-1]) + "\n" + lines[-1][:40]

    lost = json.loads(_lines(studies["run_dir"] / CHECKPOINT)[-1])["i"]
    proc = _resume(_damaged_copy(studies, tmp_path, cut))
    assert proc.returncode in (0, 1), proc.stderr[-800:]
    assert "dropped an unfinished last line" in proc.stderr
    assert f"resuming: {N_FLIGHTS - 1} of {N_FLIGHTS}" in proc.stderr
    lines = _lines(tmp_path / CHECKPOINT)
    assert len(lines) == 1 + N_FLIGHTS and json.loads(lines[-1])["i"] == lost
    ref = json.loads((studies["ref_dir"] / "mc.json").read_text())
    got = json.loads((tmp_path / "mc.json").read_text())
    assert _without_wall_times(got) == _without_wall_times(ref)


def _paper_job_keys(walkers: int, seed: int) -> list[str]:
    from tools.checkpoint import job_key
    from tools.evaluate import EvalSettings
    from tools.study import paper_jobs

    return [job_key(j) for j in paper_jobs(walkers, EvalSettings(seed=seed))]


def test_job_keys_are_stable_across_processes_and_name_every_setting() -> None:
    from dataclasses import replace

    from tools.checkpoint import job_key
    from tools.evaluate import EvalSettings
    from tools.faults import FaultSettings
    from tools.study import paper_jobs

    code = ("from tests.test_study_resume import _paper_job_keys; "
            "print(' '.join(_paper_job_keys(2, 3)))")  # fmt: skip
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    repo = Path(__file__).resolve().parents[1]
    other = subprocess.run([sys.executable, "-c", code], cwd=repo, env=env, capture_output=True,
                           text=True, timeout=60, check=True).stdout.split()  # fmt: skip
    keys = _paper_job_keys(2, 3)
    assert other == keys and len(keys) == 3 * 2 * 3 and len(set(keys)) == len(keys)
    job = paper_jobs(1, EvalSettings())[0]
    changed = [
        replace(job, method="fixed:10"),
        replace(job, seed=1),
        replace(job, settings=EvalSettings(seed=1)),
        replace(job, settings=EvalSettings(faults=FaultSettings(latency_s=0.1))),
        replace(job, settings=EvalSettings(arrive_tol_m=0.1 + 1e-15)),  # the 15th digit of a float
    ]
    assert len({job_key(j) for j in [job, *changed]}) == 1 + len(changed)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--walks", "/tmp", "--out", "/tmp/a", "--resume", "/tmp/b"], "the same directory"),
        (["--monte-carlo", "2", "--resume", "/tmp"], "give the study's --json FILE too"),
        (
            ["--monte-carlo", "2", "--json", "/tmp/a/mc.json", "--resume", "/tmp/b"],
            "the directory of --json",
        ),  # fmt: skip
        (
            [
                "--monte-carlo",
                "2",
                "--mc-replay",
                "1",
                "--json",
                "/tmp/mc.json",
                "--resume",
                "/tmp",
            ],
            "drop --resume",
        ),  # fmt: skip
        (["--walk", "generate:straight", "--resume", "/tmp"], "for a study"),
    ],
)
def test_resume_flags_that_do_not_fit_are_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.cli import main as wary_main

    assert wary_main(["eval", "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wary eval: error:") and message in err and "\n" not in err


def test_resume_without_a_checkpoint_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.cli import main as wary_main

    assert wary_main(["eval", "--quiet", *STUDY[1:-1], str(tmp_path / "mc.json"), "--resume",
                      str(tmp_path)]) == 2  # fmt: skip
    assert not (tmp_path / "mc.json").exists()
    err = capsys.readouterr().err.strip()
    assert err == (f"wary eval: error: --resume: no checkpoint {tmp_path / CHECKPOINT} (the study "
                   "writes it there)")  # fmt: skip
