"""Fuzzing the companion daemon's config TOML (companion/config.py).

Property (docs/fuzzing.md): any config either parses into a ``DaemonConfig`` whose invariants
hold (a valid scenario, an id that fits a Zenoh key, rates and timeouts in their ranges, a goal
and take-off altitude inside the room, take-off only with arming, a port in 0-65535) and whose
Zenoh settings build a zenoh Config, or raises ``InputError`` whose one-line message names the
config (or, for a signing key, the key file); a value zenoh refuses names its zenoh key.  Seeds:
the shipped demo config, and the same with the scenario written inline.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from hypothesis import example, given
from hypothesis import strategies as st

from companion.config import (
    CONFIG_DIR,
    FAILSAFE_RANGES,
    START_ON,
    DaemonConfig,
    load_config,
    parse_config,
)
from companion.errors import InputError
from companion.scenario import BUILTIN_DIR
from companion.zenoh_io import build_config
from tests.fuzzutil import (
    assert_clean_rejection,
    check_reader,
    edits,
    fuzz_settings,
    json_values,
    mutate,
    tree_mutations,
)
from tests.test_fuzz_scenario import scenario_invariants

SOURCE = "/nonexistent-fuzz-dir/companion.toml"
DEMO_BYTES = (CONFIG_DIR / "demo.toml").read_bytes()
DEMO = tomllib.loads(DEMO_BYTES.decode())
INLINE = {
    **{k: v for k, v in DEMO.items() if k != "scenario"},
    **tomllib.loads((BUILTIN_DIR / "paper-room.toml").read_text()),
}
SEEDS = {"demo": DEMO, "inline": INLINE}
toml_values = st.one_of(
    json_values,
    st.datetimes(),
    st.sampled_from(["paper-room", "demo-crossing", "x.toml", "~nobody-such/k.key", "a\x00b"]),
)
_ID = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


def config_invariants(c: DaemonConfig) -> None:
    scenario_invariants(c.scenario)
    assert 1 <= len(c.drone_id) <= 64 and set(c.drone_id) <= _ID
    m = c.mavlink
    assert isinstance(m.url, str) and 0 < m.system_id < 256
    for key, (lo, hi) in FAILSAFE_RANGES.items():  # every failsafe value inside its range
        assert lo <= getattr(m if hasattr(m, key) else c.failsafe, key) <= hi, key
    assert 0 < m.autopilot_timeout_s <= 3600.0
    f = c.flight
    assert all(isinstance(b, bool) for b in (f.arm, f.takeoff, f.land, f.exit_after_land))
    assert f.arm or not f.takeoff
    assert f.start_on in START_ON
    assert 0 <= f.wait_for_person_s <= 3600.0 and 0 <= f.hold_at_goal_s <= 3600.0
    room = c.scenario.room
    x, y, z = c.goal_enu_m
    assert all(math.isfinite(v) for v in (x, y, z))
    assert room.contains_xy(x, y) and room.z_min_m <= z <= room.z_max_m
    assert room.z_min_m <= c.takeoff_alt_m <= room.z_max_m
    assert 0 < c.replan_period_s <= 10.0 and isinstance(c.method, str)
    assert c.log_path is None or (isinstance(c.log_path, str) and c.log_path)
    assert c.foxglove_port is None or 0 <= c.foxglove_port < 65536
    try:  # the daemon's next step: an InputError naming the zenoh key if zenoh refuses a value
        build_config(c.zenoh)
    except InputError as exc:
        assert_clean_rejection(exc, InputError, "zenoh config")


def _parse_property(data: dict, source: str = SOURCE) -> None:
    try:
        c = parse_config(data, source)
    except InputError as exc:
        msg = assert_clean_rejection(exc, InputError)
        assert source in msg or "signing key" in msg, msg
    else:
        config_invariants(c)


@fuzz_settings(120)
@given(st.sampled_from(sorted(SEEDS)).flatmap(lambda n: tree_mutations(SEEDS[n], toml_values)))
@example({**DEMO, "flight": {**DEMO["flight"], "takeoff_alt_m": 10**400}})
@example({**DEMO, "flight": {**DEMO["flight"], "goal": [0, 0, 10**400]}})
@example({**DEMO, "mavlink": {**DEMO["mavlink"], "signing_key_file": "a\x00b"}})
@example({**DEMO, "mavlink": {**DEMO["mavlink"], "signing_key_file": "~nobody-such/k.key"}})
@example({**DEMO, "scenario": "x" * 300})
@example({**DEMO, "zenoh": {"json5": {"mode": float("nan")}}})
@example({**DEMO, "zenoh": {"mode": "nonsense"}})
def test_config_tables_mutated(data):
    _parse_property(data)


@fuzz_settings(120)
@given(edits)
def test_config_files_mutated(tmp_path_factory, es):
    path = tmp_path_factory.getbasetemp() / "fuzz-companion.toml"
    path.write_bytes(mutate(DEMO_BYTES, es))
    check_reader(lambda: load_config(path), InputError, config_invariants, str(path))


@fuzz_settings(40)
@given(st.text(max_size=30))
@example("x" * 300)
@example("a\x00b")
def test_config_names(name):
    check_reader(lambda: load_config(name), InputError, config_invariants)


def test_regressions_found_by_fuzzing(tmp_path):
    for data, reason in (
        ({**DEMO, "flight": {**DEMO["flight"], "takeoff_alt_m": 10**400}}, "takeoff_alt_m"),
        ({**DEMO, "flight": {**DEMO["flight"], "goal": [0, 0, 10**400]}}, "goal"),
        ({**DEMO, "mavlink": {**DEMO["mavlink"], "signing_key_file": "a\x00b"}}, "signing"),
        ({**DEMO, "mavlink": {**DEMO["mavlink"], "signing_key_file": "~nobody-such/k"}}, "signing"),
    ):
        try:
            parse_config(data, SOURCE)
        except InputError as exc:
            assert_clean_rejection(exc, InputError, reason)
        else:
            raise AssertionError(f"accepted {data}")
    big = tmp_path / "big.toml"
    big.write_bytes(DEMO_BYTES + b"\n[foxglove]\nport = " + b"7" * 5000 + b"\n")
    for name, reason in ((big, "not valid TOML"), ("x" * 300, "")):
        try:
            load_config(name)
        except InputError as exc:
            assert_clean_rejection(exc, InputError, reason)
        else:
            raise AssertionError(f"loaded {name}")
    config_invariants(load_config("demo"))
    assert Path(SOURCE).parent.exists() is False
