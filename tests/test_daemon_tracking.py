"""The daemon's tracking check over real processes on 127.0.0.1 (`wary sitl` + `wary companion`):
the vehicle's LOCAL_POSITION_NED against the reference streamed at its sample time, fed to
``Pipeline.observe_tracking`` in the core process (docs/daemon.md "Tracking").

- calm (no disturbance): the guarantee holds, the largest observed error stays under E, and
  only the tolerance separates it from an escape;
- wind beyond the calibrated bound (``--disturbance overload:F``): the daemon reports the
  guarantee lost, widens the planner's box (or lands), in its lines, its /state messages (Zenoh
  and the log) and its summary.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from companion.flightlog import read_log
from companion.places_file import load_places, save_places
from companion.scenario import load_scenario
from companion.tracking import TRACKING_TOL_M
from companion.zenoh_io import ZenohSettings, open_session
from tools.demo import Rig

pytestmark = [pytest.mark.network, pytest.mark.slow]

WIND = "overload:4"  # four times the calibrated disturbance


PLACE_M = [0.5, 1.0]  # a place an earlier flight learned (the calm flight starts with it)


def _fly(tmp_path, *sitl_args: str, places: bool = False) -> dict:
    sc = load_scenario("demo-crossing")
    rig = Rig(sc, tmp_path)
    zenoh_states: list[dict] = []  # wary/drones/d0/state as a Zenoh subscriber sees it
    session = None
    places_file = tmp_path / "places.json"
    extra = []
    if places:
        save_places(places_file, [PLACE_M], sc.room)
        extra = ["--places", str(places_file)]
    try:
        rig.start_sitl(*sitl_args)
        rig.start_companion("--wait-for-person", "0", *extra)  # nobody comes: fly at once
        assert rig.companion is not None
        assert rig.wait_phase("waiting_autopilot", 60.0), rig.companion.lines  # zenoh is up
        session = open_session(ZenohSettings(connect=(rig.zenoh_endpoint,)))
        session.declare_subscriber(
            "wary/drones/d0/state",
            lambda smp: zenoh_states.append(json.loads(smp.payload.to_bytes())),
        )
        rc = rig.companion.wait(120.0)
    finally:
        if session is not None:
            session.close()
        rig.close()
    assert rig.companion is not None
    summary = rig.companion_summary()
    states = [r.data for r in read_log(rig.log_path) if r.topic == "/state"]
    kept = load_places(places_file, sc.room).tolist() if places else None
    return {"rc": rc, "summary": summary, "states": states, "lines": rig.companion.lines,
            "sitl": rig.sitl_counters(), "zenoh_states": zenoh_states,
            "places_kept": kept}  # fmt: skip


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> dict:
    """The calm and the windy flight at the same time (two rigs on their own ports), so the
    module costs one flight's time."""
    with ThreadPoolExecutor(2) as pool:
        calm = pool.submit(_fly, tmp_path_factory.mktemp("calm"), places=True)
        windy = pool.submit(_fly, tmp_path_factory.mktemp("wind"), "--disturbance", WIND)
        return {"calm": calm.result(), "wind": windy.result()}


def test_calm_flight_keeps_the_guarantee_and_its_error_under_the_tolerance(flights):
    f = flights["calm"]
    tr = f["summary"]["tracking"]
    print("\ncalm tracking:", json.dumps(tr), "sitl:", f["sitl"].get("max_tracking_error_m"))
    assert f["rc"] == 0 and f["summary"]["reached_goal"], f["lines"]
    assert tr["guarantee_holds"] is True
    assert tr["tracking_escapes"] == 0 and tr["widenings"] == 0 and tr["landings"] == 0
    assert tr["matched"] > 200  # the mission's samples were all checked (50 Hz, ~10 s)
    assert tr["refused"]["nonfinite"] == 0 and tr["refused"]["bad_stamp"] == 0
    bound = np.asarray(tr["effective_bound_m"])
    err = np.asarray(tr["max_observed_error_m"])
    assert err.max() > 0.01  # it flew (east): the lag along the motion is seen
    # calm, the error stays below E itself, and the escape threshold E + tolerance is at least
    # 1.5 times it (docs/daemon.md: the calm flights measured ~0.08-0.09 m against 0.186 m)
    assert np.all(err < bound), (err, bound)
    assert np.all(bound + TRACKING_TOL_M > 1.5 * err), (err, bound)
    # /state (5 Hz, logged as published on Zenoh) carries the same guarantee state
    assert f["states"] and all(s["guarantee_holds"] is True for s in f["states"])
    assert np.allclose(f["states"][-1]["max_observed_error_m"], err, atol=1e-4)
    z = f["zenoh_states"]
    assert len(z) > 20 and all(s["guarantee_holds"] is True for s in z)
    assert max(max(s["max_observed_error_m"]) for s in z) == pytest.approx(err.max(), abs=0.01)


def test_the_places_file_is_read_at_start_and_kept_at_the_end(flights):
    """``--places FILE`` (issue 19): the flight starts with the places in it and writes the
    places it knows at the end (nobody came, so the same one), atomically."""
    f = flights["calm"]
    assert f["places_kept"] == [PLACE_M]
    assert any("places: 1 kept in" in ln for ln in f["lines"]), f["lines"][-5:]


def test_wind_beyond_the_bound_is_reported_lost_and_widens_or_lands(flights):
    f = flights["wind"]
    tr = f["summary"]["tracking"]
    print("\nwind tracking:", json.dumps(tr), "sitl:", f["sitl"])
    lines = [ln for ln in f["lines"] if "guarantee" in ln or "widened" in ln or "landing" in ln]
    print("\n".join(lines))
    assert f["rc"] == 0, f["lines"]
    assert tr["guarantee_holds"] is False
    assert tr["tracking_escapes"] >= 1
    assert tr["widenings"] + tr["landings"] >= 1
    err = np.asarray(tr["max_observed_error_m"])
    bound0 = np.asarray(f["states"][0]["effective_bound_m"])  # the calibrated E
    assert np.any(err > bound0 + TRACKING_TOL_M)  # a real escape, beyond the tolerance
    if tr["widenings"]:  # the box grew to 1.25 x the largest error on some axis
        assert np.any(np.asarray(tr["effective_bound_m"]) > bound0 + 1e-3)
    assert any(ln.startswith("wary companion: guarantee lost") for ln in f["lines"])
    # /state: holds first, then lost for good
    holds = [s["guarantee_holds"] for s in f["states"]]
    assert holds[0] is True and holds[-1] is False
    first_lost = holds.index(False)
    assert not any(holds[first_lost:])
    # and on Zenoh: lost, with the widened box
    z = f["zenoh_states"]
    assert z and z[-1]["guarantee_holds"] is False
    assert np.allclose(z[-1]["effective_bound_m"], tr["effective_bound_m"], atol=1e-3)
