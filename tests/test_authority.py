"""``companion.mavlink.authority.Commanded``: a disarm, mode change or failsafe the companion did
not command is an override, found on the first heartbeat that shows it; its own commands (and the
heartbeat still showing the old state for a while after one) are not."""

from __future__ import annotations

import pytest

from companion.mavlink.action import FlightMode
from companion.mavlink.authority import GRACE_S, Commanded
from companion.mavlink.link import mavlink2

ACTIVE, CRITICAL = mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_CRITICAL


def _flying(t_s: float = 0.0) -> Commanded:
    """Offboard, then armed, both accepted and seen, as the daemon's mission starts."""
    c = Commanded()
    c.observe(False, FlightMode.HOLD, ACTIVE, t_s)
    for what, value in (("mode", FlightMode.OFFBOARD), ("armed", True)):
        c.begin(what, value)
        c.end(what, True, t_s)
    assert c.observe(True, FlightMode.OFFBOARD, ACTIVE, t_s + 0.5) is None
    return c


def test_a_foreign_disarm_is_an_override_on_the_first_heartbeat_and_only_once():
    c = _flying()
    ov = c.observe(False, FlightMode.OFFBOARD, ACTIVE, 10.0)
    assert ov is not None and ov.what == "disarm" and ov.t_s == 10.0
    assert "disarmed without a command" in ov.describe()
    assert c.observe(False, FlightMode.HOLD, ACTIVE, 11.0) is None and c.overrides == 1


@pytest.mark.parametrize(
    "status,what,text",
    [(ACTIVE, "mode", "mode changed to hold"), (CRITICAL, "failsafe", "failsafe")],
)
def test_a_foreign_mode_change_or_a_failsafe_is_an_override(status, what, text):
    ov = _flying().observe(True, FlightMode.HOLD, status, 10.0)
    assert ov is not None and ov.what == what and text in ov.describe(), ov
    assert ov.expected == "offboard" and ov.observed == "hold"


def test_an_unknown_mode_is_an_override_too():
    ov = _flying().observe(True, None, ACTIVE, 10.0)  # e.g. PX4 POSCTL: a pilot's switch
    assert ov is not None and ov.observed == "another mode"


def test_our_own_commands_and_the_old_state_during_the_grace_are_not():
    c = _flying()
    c.begin("mode", FlightMode.HOLD)  # in flight: old or new may show
    assert c.observe(True, FlightMode.OFFBOARD, ACTIVE, 10.0) is None
    c.end("mode", True, 10.0)
    assert c.observe(True, FlightMode.OFFBOARD, ACTIVE, 10.0 + GRACE_S - 0.1) is None  # in flight
    assert c.observe(True, FlightMode.HOLD, ACTIVE, 10.0 + GRACE_S + 1.0) is None
    c.begin("mode", FlightMode.LAND)
    c.end("mode", True, 20.0)
    assert c.observe(True, FlightMode.LAND, ACTIVE, 21.0) is None
    assert c.observe(False, FlightMode.LAND, ACTIVE, 30.0) is None  # disarmed after landing
    assert c.overrides == 0


def test_the_old_state_after_the_grace_is_an_override_and_a_refusal_keeps_the_old():
    c = _flying()
    c.begin("mode", FlightMode.HOLD)
    c.end("mode", True, 10.0)
    ov = c.observe(True, FlightMode.OFFBOARD, ACTIVE, 10.0 + GRACE_S + 0.1)
    assert ov is not None and ov.expected == "hold"
    c = _flying()
    c.begin("mode", FlightMode.HOLD)
    c.end("mode", False, 10.0)  # refused: offboard is still what we commanded
    assert c.observe(True, FlightMode.OFFBOARD, ACTIVE, 10.5) is None
    assert c.observe(True, FlightMode.HOLD, ACTIVE, 11.0) is not None


def test_an_unanswered_command_or_a_lost_link_stops_watching():
    c = _flying()
    c.begin("mode", FlightMode.HOLD)
    c.end("mode", None, 10.0)  # no ACK: it may have acted
    assert c.observe(True, FlightMode.HOLD, ACTIVE, 20.0) is None
    assert c.observe(False, FlightMode.HOLD, ACTIVE, 21.0) is not None  # armed still watched
    c = _flying()
    c.forget()
    assert c.observe(False, FlightMode.LAND, CRITICAL, 20.0) is None


def test_taking_control_of_an_armed_vehicle_watches_its_arming():
    c = Commanded()
    c.observe(True, FlightMode.HOLD, ACTIVE, 0.0)  # a restarted daemon, vehicle in the air
    c.begin("mode", FlightMode.OFFBOARD)
    c.end("mode", True, 0.0)
    assert c.observe(True, FlightMode.OFFBOARD, ACTIVE, 1.0) is None
    ov = c.observe(False, FlightMode.OFFBOARD, ACTIVE, 5.0)
    assert ov is not None and ov.what == "disarm"
    with pytest.raises(ValueError, match="unknown watched state"):
        c.begin("yaw", 0.0)
