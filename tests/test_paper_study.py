"""The paper's user-study logs (tools/paper_study.py): every file read, hostile pickles refused."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from tools.paper_study import (
    StudyFormatError,
    metrics_path,
    read_leg_metrics,
    read_study_run,
    robot_start_s,
)
from tools.walkio import WalkFormatError, detect_format, load_walk


def _study_files(shared_data: Path) -> list[Path]:
    files = sorted((shared_data / "paper_study_dev").glob("*/*_positions.pkl"))
    assert len(files) == 28  # participants 0-4, coffee and nocoffee, one run per robot model
    return files


def test_every_study_run_reads_as_a_walk_through_the_room(shared_data: Path) -> None:
    for f in _study_files(shared_data):
        assert detect_format(f) == "study"
        w = load_walk(f)
        # she starts near (1.61, -1.02) and ends near the goal (-0.17, 2.60), in the room
        assert np.linalg.norm(w.xy_m[0] - [1.61, -1.02]) < 0.3, f
        assert np.linalg.norm(w.xy_m[-1] - [-0.17, 2.60]) < 0.6, f
        assert 12.0 < w.duration_s < 25.0, f
        assert w.z_m is not None and 1.5 < float(np.median(w.z_m)) < 1.9  # a hat, as in the bags
        # the paper's drone set off a second or two after the log began
        assert w.robot_start_s is not None and 0.5 < w.robot_start_s < 3.0, f
        legs = read_leg_metrics(metrics_path(f))
        assert len(legs) >= 1 and 0.0 < legs[0].min_distance_m < 2.5


def test_legs_are_joined_on_one_clock(shared_data: Path) -> None:
    run = read_study_run(shared_data / "paper_study_dev/coffee/p2_coffee_adaptive_positions.pkl")
    assert len(run.leg_starts) == 2
    k = run.leg_starts[1]
    step_s = float(np.median(np.diff(run.t_s[:k])))
    assert run.t_s[k] - run.t_s[k - 1] == pytest.approx(step_s)
    assert np.all(np.diff(run.t_s) >= 0)
    # p2 was still walking when the leg changed: the second leg continues where the first ended
    assert np.linalg.norm(run.human_enu_m[k, :2] - run.human_enu_m[k - 1, :2]) < 0.1
    assert robot_start_s(run) == pytest.approx(1.3, abs=0.15)


class _Evil:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        import os

        return (os.system, ("echo pwned > /dev/null",))


def _dump(tmp_path: Path, obj: object, protocol: int = 0) -> Path:
    p = tmp_path / "p9_coffee_adaptive_positions.pkl"
    p.write_bytes(pickle.dumps(obj, protocol=protocol))
    return p


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_a_pickle_that_would_run_code_is_refused_without_running_it(
    tmp_path: Path, protocol: int
) -> None:
    p = _dump(tmp_path, [[{"time": 0.0, "human_position": _Evil()}]], protocol)
    with pytest.raises(StudyFormatError, match="refused global (posix|os).system"):
        read_study_run(p)
    with pytest.raises(WalkFormatError, match="refused global"):
        load_walk(p)


def test_builtins_and_other_classes_are_refused(tmp_path: Path) -> None:
    import collections

    for obj in (collections.OrderedDict(a=1), {1, 2}, np.random.default_rng(0)):
        p = _dump(tmp_path, [[obj]], 2)
        with pytest.raises(StudyFormatError, match="refused global"):
            read_study_run(p)


def _sample(t: float, h: object = None, r: object = None) -> dict[str, object]:
    return {
        "time": t,
        "human_position": np.array([0.0, 0.0, 1.7]) if h is None else h,
        "robot_position": np.array([0.0, 1.0, 1.5]) if r is None else r,
    }


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        ({"not": "a list"}, "list of legs"),
        ([], "list of legs"),
        ([[]], "non-empty list of samples"),
        ([[{"time": 0.0}]], "expected a dict with time"),
        ([[_sample(float("nan"))]], "not a finite number"),
        ([[_sample("0.1")]], "not a finite number"),
        ([[_sample(0.0, h=np.array([0.0, np.inf, 1.0]))]], "human_position is not finite"),
        ([[_sample(0.0, h=np.array([0.0, 1.0]))]], "human_position is not 3 floats"),
        ([[_sample(0.0, r=[0.0, 1.0, 2.0])]], "robot_position is not 3 floats"),
        ([[_sample(1.0), _sample(0.5)]], "time goes backwards"),
    ],
)
def test_garbage_inside_a_harmless_pickle_is_refused_with_a_reason(
    tmp_path: Path, obj: object, reason: str
) -> None:
    with pytest.raises(StudyFormatError, match=reason):
        read_study_run(_dump(tmp_path, obj, 2))


def test_truncated_empty_and_oversized_files_are_refused(tmp_path: Path, shared_data: Path) -> None:
    good = (
        shared_data / "paper_study_dev/nocoffee/p0_nocoffee_adaptive_positions.pkl"
    ).read_bytes()
    p = tmp_path / "cut_positions.pkl"
    p.write_bytes(good[: len(good) // 2])
    with pytest.raises(StudyFormatError, match="damaged pickle"):
        read_study_run(p)
    p.write_bytes(b"")
    with pytest.raises(WalkFormatError, match="empty file"):
        load_walk(p)
    with pytest.raises(StudyFormatError):
        read_study_run(p)
    big = tmp_path / "big_positions.pkl"
    with big.open("wb") as fh:
        fh.truncate(17 * 1024 * 1024)
    with pytest.raises(StudyFormatError, match="more than a study log"):
        read_study_run(big)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "no rows"),
        ("1.0 2.0\n", "expected 3 numbers"),
        ("inf abc 3\n", "not a number"),
        ("inf nan 3\n", "non-finite"),
        ("nan 0.3 13\n", "non-finite"),
    ],
)
def test_metrics_garbage_is_refused(tmp_path: Path, text: str, reason: str) -> None:
    p = tmp_path / "p9_coffee_adaptive_metrics.txt"
    p.write_text(text)
    with pytest.raises(StudyFormatError, match=reason):
        read_leg_metrics(p)


@pytest.mark.slow
def test_wary_predict_runs_on_every_study_file(shared_data: Path, tmp_path: Path) -> None:
    import json

    from tools.cli import main as wary_main

    for f in _study_files(shared_data):
        out = tmp_path / (f.stem + ".json")
        code = wary_main(
            ["predict", "--walk", str(f), "--scenario", "paper-room", "--dt", "0.2",
             "--horizon", "1.0", "--cell", "0.1", "--quiet", "--json", str(out)]
        )  # fmt: skip
        assert code == 0, f.name
        report = json.loads(out.read_text())
        # one update per 0.2 s of her walk (repeats dropped: about 10-16 s), posteriors normalised
        assert len(report["t"]) >= 45, f.name
        for post in report["beta_posterior"]:
            assert abs(sum(post) - 1.0) < 1e-6
