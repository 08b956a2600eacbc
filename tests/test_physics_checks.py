"""Calibration and configs checked against physics (issue 14, findings 5 and 6).

- A calibration artifact is checked against the vehicle it names, not only against itself: a
  bound below the closed form of that vehicle's limits, or a box its sampled controller cannot
  keep, is refused with the numbers (a forged artifact with every bound and box halved passed).
- Companion and SITL compare their certificates by digest when they connect: the SITL serves it
  as read-only parameters, and the daemon refuses to fly a vehicle with another certificate
  (real ``wary sitl`` and ``wary companion`` processes on 127.0.0.1).
- Failsafe values that defeat the failsafe are refused with their range.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.artifact import (
    DIGEST_PARAMS,
    SHIPPED_PATH,
    certificate_digest,
    digest_param_values,
    load_certificate,
)
from calibration.errors import CalibrationError
from companion.certificate import verdict
from companion.config import FAILSAFE_RANGES, parse_config
from companion.errors import InputError
from companion.flightlog import read_log
from companion.mavlink import signing as csigning
from companion.scenario import load_scenario
from sitl import factory
from sitl.testing import LockstepLink
from tests.test_calibration_artifact import _rewrite as rewrite_artifact
from tools.cli import main
from tools.demo import Rig

SHIPPED = load_certificate()


def _rewrite(dst: Path, edit: Callable[[dict[str, Any]], None]) -> Path:
    """The shipped artifact with its manifest edited by ``edit`` (the tables kept)."""
    return rewrite_artifact(SHIPPED_PATH, dst, edit)


def _scale_every_bound(factor: float) -> Callable[[dict[str, Any]], None]:
    """Every bound the manifest states, and every controller's box, times ``factor``: a forger
    who keeps the artifact consistent with itself."""

    def edit(m: dict[str, Any]) -> None:
        for key in ("bound_m", "box_side_m", "closed_form_m", "continuous_bound_m",
                    "grid_bound_m"):  # fmt: skip
            m[key] = [None if x is None else x * factor for x in m[key]]
        for c in m["controllers"]:
            c["box_m"] *= factor

    return edit


# -- the artifact against the vehicle's physics ---------------------------------------------------


def test_forged_calibration_with_every_bound_halved_is_refused_with_both_numbers(tmp_path, capsys):
    forged = _rewrite(tmp_path / "forged.npz", _scale_every_bound(0.5))
    # x: bound 0.0731974 m against the closed form 0.138530 m of paper-crazyflie's limits
    match = r"axis x bound 0\.0731974 m is below 0\.13853 m, the closed form"
    with pytest.raises(CalibrationError, match=match):
        load_certificate(forged)
    with pytest.raises(CalibrationError, match=match):  # what the SITL loads it with
        factory.load_vehicle_and_certificate(None, str(forged))
    rc = main(["sitl", "--mavlink", "udpin:127.0.0.1:9", "--calibration", str(forged)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "0.0731974 m is below 0.13853 m" in err, err


def test_a_box_above_the_closed_form_but_below_the_sampled_bound_is_refused(tmp_path):
    # 0.140 m: above the continuous-time bound 0.138530 m, below the sampled-data bound 0.146395
    # m that the controller held for 10 ms needs: its filter would run out of control
    def edit(m: dict[str, Any]) -> None:
        m["bound_m"][0] = m["bound_m"][1] = 0.140
        m["controllers"][0]["box_m"] = m["controllers"][1]["box_m"] = 0.140

    bad = _rewrite(tmp_path / "tight.npz", edit)
    with pytest.raises(CalibrationError, match=r"axis x box 0\.14 m is not invariant .* 0\.01 s"):
        load_certificate(bad)


def test_digest_names_what_the_flight_depends_on(tmp_path):
    resaved = tmp_path / "resaved.npz"
    shutil.copy(SHIPPED_PATH, resaved)
    again = _rewrite(tmp_path / "again.npz", lambda m: m["info"].update(note="re-run"))
    assert certificate_digest(load_certificate(resaved)) == certificate_digest(SHIPPED)
    assert certificate_digest(load_certificate(again)) == certificate_digest(SHIPPED)
    wider = load_certificate(_rewrite(tmp_path / "wider.npz", _scale_every_bound(1.1)))
    assert certificate_digest(wider) != certificate_digest(SHIPPED)
    ours, theirs = digest_param_values(SHIPPED), digest_param_values(wider)
    assert all(0 <= v < 2**24 and v == int(v) for v in ours.values())
    assert verdict(ours, ours) is True and verdict(theirs, ours) is False
    assert verdict({}, ours) is None
    assert verdict({DIGEST_PARAMS[0]: ours[DIGEST_PARAMS[0]]}, ours) is False  # partial answer


def test_sitl_serves_its_certificate_digest_as_read_only_parameters():
    vehicle, cert = factory.load_vehicle_and_certificate()
    ap = factory.make_autopilot(vehicle, cert)
    with LockstepLink(ap) as link:
        got = {}
        for name in DIGEST_PARAMS:
            link.client.mav.param_request_read_send(1, 1, name.encode(), -1)
            pv = [m for m in link.step(0.01) if m.get_type() == "PARAM_VALUE"]
            assert len(pv) == 1, name
            got[name] = float(pv[0].param_value)
        link.client.mav.param_set_send(1, 1, DIGEST_PARAMS[0].encode(), 1.0, 9)
        after = [m for m in link.step(0.01) if m.get_type() == "PARAM_VALUE"]
    assert got == digest_param_values(SHIPPED)
    assert float(after[0].param_value) == got[DIGEST_PARAMS[0]]  # refused: read only
    assert ap.counters["read_only_param"] == 1


@pytest.mark.network
@pytest.mark.slow
def test_daemon_refuses_to_fly_a_sitl_with_another_certificate(tmp_path):
    """A real SITL flying a valid but wider certificate (every box 10 % larger): the companion
    plans with the shipped one, so its margin is not the vehicle's: it must not take off."""
    wider = _rewrite(tmp_path / "wider.npz", _scale_every_bound(1.1))
    rig = _signed_rig(tmp_path, "wait_for_person_s = 0.0")
    try:
        rig.start_sitl("--sign-key", str(tmp_path / "k.key"), "--calibration", str(wider))
        comp = rig.start_companion()
        rc = comp.wait(60.0)
        assert rig.sitl is not None and rig.sitl.alive()  # the vehicle is fine; we refused
        rig.sitl.stop()
        counters = rig.sitl_counters()
    finally:
        rig.close()
    assert rc == 1, comp.lines
    line = next(s for s in comp.lines if "error:" in s)
    print("\n" + line)
    ours = certificate_digest(SHIPPED)[:18]
    theirs = certificate_digest(load_certificate(wider))[:18]
    assert f"digest {theirs}" in line and f"digest {ours}" in line, line
    assert "another tracking certificate" in line and "refusing to fly" in line, line
    # it never commanded the vehicle: no command, no setpoint, never armed, never in the air
    assert counters.get("commands", 0) == 0 and counters.get("setpoints_accepted", 0) == 0
    assert not any("phase takeoff" in s or "armed" in s for s in comp.lines), comp.lines


def _signed_rig(tmp_path: Path, flight: str) -> Rig:
    """A Rig whose companion and SITL share a fresh key; ``flight``: the [flight] table's body."""
    csigning.make_key_file(tmp_path / "k.key")
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        'drone_id = "d0"\nscenario = "demo-crossing"\n'
        '[mavlink]\nautopilot_timeout_s = 20.0\nsigning_key_file = "k.key"\n'
        f"[flight]\n{flight}\n"
    )
    rig = Rig(load_scenario("demo-crossing"), tmp_path, config=str(cfg))
    rig.key_file = tmp_path / "k.key"  # the rig's SITL signs with the same key (not its own)
    return rig


# -- failsafe values ------------------------------------------------------------------------------

DEMO = {"drone_id": "d0", "scenario": "demo-crossing"}
DEFEATING = [
    ("failsafe", "lost_speed_mps", 1e-9),  # a lost person who never moves
    ("failsafe", "lost_speed_mps", 0.5),  # slower than people walk
    ("failsafe", "person_lost_after_s", 60.0),  # a minute unseen still "tracked"
    ("failsafe", "person_lost_after_s", 0.01),  # lost between two mocap frames
    ("mavlink", "setpoint_rate_hz", 1.0),  # PX4's offboard loss at 1 s of silence
    ("mavlink", "heartbeat_timeout_s", 0.5),  # less than one 1 Hz heartbeat period
    ("mavlink", "heartbeat_timeout_s", 60.0),  # a minute deaf before the link is lost
    ("mavlink", "telemetry_rate_hz", 1.0),  # the tracking check blind for a second
]


@pytest.mark.parametrize("table,key,value", DEFEATING, ids=[f"{k}={v:g}" for _, k, v in DEFEATING])
def test_failsafe_values_that_defeat_the_failsafe_are_refused_with_the_range(table, key, value):
    lo, hi = FAILSAFE_RANGES[key]
    with pytest.raises(InputError) as err:
        parse_config({**DEMO, table: {key: value}}, "fs.toml")
    msg = str(err.value)
    assert msg.startswith(f"fs.toml [{table}] {key}: {value:g}") and "\n" not in msg, msg
    assert f"[{lo:g}, {hi:g}]" in msg, msg
    for v in (lo, hi):  # the range is closed, and the default lies inside it
        cfg = parse_config({**DEMO, table: {key: v}}, "fs.toml")
        assert getattr(getattr(cfg, table), key) == v
    assert lo <= getattr(getattr(parse_config(DEMO), table), key) <= hi


@pytest.mark.network
@pytest.mark.slow
def test_nobody_seen_while_waiting_for_a_person_lands_instead_of_starting_the_mission(tmp_path):
    """No mocap bridge: after ``wait_for_person_s`` the mission used to start anyway, blind.  Now
    it is refused (exit 1, saying why) and the vehicle lands where it waited, never leaving the
    start for the goal (1.2 m east)."""
    rig = _signed_rig(
        tmp_path, "takeoff_alt_m = 0.6\nwait_for_person_s = 1.0\ngoal = [-0.3, 0.8, 0.6]"
    )
    try:
        rig.start_sitl("--sign-key", str(tmp_path / "k.key"))
        comp = rig.start_companion()
        rc = comp.wait(90.0)
    finally:
        rig.close()
    assert rc == 1, comp.lines
    line = next(s for s in comp.lines if "error:" in s)
    print("\n" + line)
    assert (
        "no person seen in wait_for_person_s = 1 s" in line and "not starting the mission" in line
    )
    phases = [s.split("phase ", 1)[1] for s in comp.lines if s.startswith("wary companion: phase ")]
    assert "waiting_person" in phases and "mission" not in phases, phases
    assert phases[-1] in ("landing", "landed"), phases
    p = np.array([r.data["p"] for r in read_log(rig.log_path) if r.topic == "/telemetry"])
    assert p[:, 2].max() > 0.5 and p[-1, 2] < 0.1, p[:, 2]  # it took off, waited, and landed
    assert p[:, 0].max() < -1.5 + 0.15, p[:, 0].max()  # over its start (x = -1.5 m), not east
