"""``wary calibrate`` end to end through the real dispatcher, including its error path."""

import json

import pytest

from tools.cli import main


def test_calibrate_writes_artifact_and_json(tmp_path, capsys):
    out, js = tmp_path / "a.npz", tmp_path / "a.json"
    rc = main(
        [
            "calibrate",
            "--vehicle",
            "paper-crazyflie",
            "--out",
            str(out),
            "--resolution",
            "0",
            "--json",
            str(js),
            "--no-progress",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "ratio" in text and "wall time" in text
    s = json.loads(js.read_text())
    for key in ("bound_m", "closed_form_m", "residual", "wall_s", "continuous_bound_m"):
        assert key in s
    assert s["closed_form_m"][0] == pytest.approx(0.138530, abs=1e-6)
    assert all(1.0 <= r <= 1 + 1e-5 for r in s["continuous_ratio_to_closed_form"])
    assert all(r >= 1.0 for r in s["ratio_to_closed_form"])
    assert s["wall_s"] > 0
    # --check prints what the artifact holds
    assert main(["calibrate", "--check", str(out)]) == 0
    text = capsys.readouterr().out
    assert "schema wary.calibration/1" in text and "tilt_max_rad=0.1" in text


def test_check_shipped_artifact(capsys):
    from calibration.artifact import SHIPPED_PATH

    assert main(["calibrate", "--check", str(SHIPPED_PATH)]) == 0
    text = capsys.readouterr().out
    assert "paper-crazyflie" in text and "table xy_value_m" in text


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("planner_speed_mps = -1.0", "must be >= 0"),
        ("tilt_max_rad = 2.0", "near-hover"),
        ("thrust_max_mps2 = 9.0", "cannot hover"),
    ],
)
def test_bad_vehicle_is_one_line_exit_2(tmp_path, capsys, content, match):
    base = {
        "name": '"v"',
        "gravity_mps2": "9.81",
        "tilt_max_rad": "0.1",
        "thrust_min_mps2": "7.81",
        "thrust_max_mps2": "11.81",
        "planner_speed_mps": "0.25",
        "dv_max_mps": "0.1",
        "da_max_mps2": "0.1",
    }
    key = content.split(" = ")[0]
    base[key] = content.split(" = ")[1]
    p = tmp_path / "v.toml"
    p.write_text("".join(f"{k} = {v}\n" for k, v in base.items()))
    assert main(["calibrate", "--vehicle", str(p), "--resolution", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("wary calibrate: error:") and match in err[0]
    assert "Traceback" not in err[0]


def test_truncated_artifact_check_is_one_line(tmp_path, capsys):
    from calibration.artifact import SHIPPED_PATH

    t = tmp_path / "t.npz"
    t.write_bytes(SHIPPED_PATH.read_bytes()[:100])
    assert main(["calibrate", "--check", str(t)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "truncated or corrupt" in err[0]


def test_bad_resolution(capsys):
    assert main(["calibrate", "--resolution", "7", "--no-progress"]) == 2
    assert "resolution 7" in capsys.readouterr().err
