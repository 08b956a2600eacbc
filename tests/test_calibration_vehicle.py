"""Vehicle TOML loading and validation, the per-axis systems and the closed form."""

import math

import pytest

from calibration.errors import CalibrationError
from calibration.vehicle import VehicleParams, builtin_names, load_vehicle

PAPER = """
name = "t"
gravity_mps2 = 9.81
tilt_max_rad = 0.1
thrust_min_mps2 = 7.81
thrust_max_mps2 = 11.81
planner_speed_mps = 0.25
dv_max_mps = 0.1
da_max_mps2 = 0.1
"""


def _write(tmp_path, text, name="v.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_builtin_paper_crazyflie_values():
    assert "paper-crazyflie" in builtin_names()
    v = load_vehicle("paper-crazyflie")
    assert v == VehicleParams("paper-crazyflie", 9.81, 0.1, 7.81, 11.81, 0.25, 0.1, 0.1)
    assert v.accel_xy_max_mps2 == pytest.approx(9.81 * math.tan(0.1))
    assert v.accel_z_up_max_mps2 == pytest.approx(2.0)
    assert v.accel_z_down_max_mps2 == pytest.approx(2.0)


def test_axis_systems_and_closed_form():
    xy, y, z = load_vehicle("paper-crazyflie").axis_systems()
    assert xy == y
    assert xy.w_max_mps == pytest.approx(0.35)
    # (p + d_v)^2 / (a_min - d_a): 0.35^2 / (9.81 tan 0.1 - 0.1) and 0.35^2 / (2 - 0.1)
    assert xy.closed_form_bound_m() == pytest.approx(0.1225 / (9.81 * math.tan(0.1) - 0.1))
    assert xy.closed_form_bound_m() == pytest.approx(0.138530, abs=1e-6)
    assert z.closed_form_bound_m() == pytest.approx(0.1225 / 1.9)


def test_z_uses_the_weaker_direction(tmp_path):
    text = PAPER.replace("thrust_min_mps2 = 7.81", "thrust_min_mps2 = 9.0")  # down: 0.81
    z = load_vehicle(_write(tmp_path, text)).axis_systems()[2]
    assert z.closed_form_bound_m() == pytest.approx(0.1225 / (0.81 - 0.1))


def test_load_from_path(tmp_path):
    v = load_vehicle(_write(tmp_path, PAPER))
    assert v.name == "t" and v.tilt_max_rad == 0.1


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("planner_speed_mps = 0.25", "planner_speed_mps = -0.25", "planner_speed_mps.*>= 0"),
        ("tilt_max_rad = 0.1", "tilt_max_rad = 2.0", "tilt_max_rad = 2.0.*near-hover"),
        ("thrust_max_mps2 = 11.81", "thrust_max_mps2 = 9.0", "cannot hover"),
        ("thrust_min_mps2 = 7.81", "thrust_min_mps2 = 10.0", "cannot descend"),
        ("dv_max_mps = 0.1", 'dv_max_mps = "fast"', "dv_max_mps: expected a number"),
        ("da_max_mps2 = 0.1", "da_max_mps2 = true", "da_max_mps2: expected a number"),
        ("da_max_mps2 = 0.1", "da_max_mps2 = 1.5", "overpower"),
        ("gravity_mps2 = 9.81", "gravity_mps2 = nan", "finite"),
        ('name = "t"', 'name = ""', "name"),
        ("dv_max_mps = 0.1", "", r"missing key\(s\) \['dv_max_mps'\]"),
        ("dv_max_mps = 0.1", "dv_max_mps = 0.1\nspeed = 3", r"unknown key\(s\) \['speed'\]"),
        ("dv_max_mps = 0.1", "dv_max_mps = [", "not valid TOML"),
    ],
)
def test_bad_vehicle_files(tmp_path, old, new, match):
    assert old in PAPER
    with pytest.raises(CalibrationError, match=match):
        load_vehicle(_write(tmp_path, PAPER.replace(old, new)))


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(CalibrationError, match="not a built-in"):
        load_vehicle("no-such-vehicle")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationError, match="UTF-8"):
        load_vehicle(p)


def test_dataclass_validates_on_construction():
    with pytest.raises(CalibrationError, match="tilt"):
        VehicleParams("x", 9.81, 1.3, 7.81, 11.81, 0.25, 0.1, 0.1)
    assert isinstance(CalibrationError("x"), ValueError)
