"""Fuzzing the small readers: MAVLink signing key files (companion and SITL), the mocap bridge's
``[mocap]`` TOML, and the SITL's flag values (geofence, start position, MAVLink URL).

Property (docs/fuzzing.md): any input either gives a valid value (a 32-byte non-zero key; a
``MocapConfig`` with a finite transform and person ids that fit a Zenoh key; a geofence with
finite lo < hi; three finite numbers; a UDP URL with a port in 1..65535), or raises the reader's
error type (``InputError`` / ``SitlError``) with a one-line message naming the source.
"""

from __future__ import annotations

import math
import re

from hypothesis import example, given
from hypothesis import strategies as st

from companion.errors import InputError
from companion.mavlink.signing import load_key_file
from sitl.errors import SitlError
from sitl.factory import parse_vec3
from sitl.mavlink_endpoint import parse_url
from sitl.reference import Geofence
from sitl.signing import load_key
from tests.fuzzutil import assert_clean_rejection, edits, fuzz_settings, json_values, mutate
from tools.mocap_live import MocapConfig, load_mocap_config

KEY_TEXT = (bytes(range(1, 33)).hex() + "\n").encode()
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

# ----------------------------------------------------------------------------- signing keys


@fuzz_settings(150)
@given(st.one_of(edits.map(lambda es: mutate(KEY_TEXT, es)), st.binary(max_size=80)))
@example(b"0" * 64)  # the all-zero key: "no signing" in MAVLink
@example(b"\xff" * 64)
@example("\u0661".encode() * 64)  # non-ASCII digits
def test_signing_key_files(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "fuzz.key"
    path.write_bytes(data)
    for load, error in ((load_key_file, InputError), (load_key, SitlError)):
        try:
            key = load(path)
        except error as exc:
            assert_clean_rejection(exc, error, str(path))
        else:
            assert isinstance(key, bytes) and len(key) == 32 and key != bytes(32)
            assert data.decode("ascii").strip().lower() == key.hex()


# ----------------------------------------------------------------------------- mocap config

MOCAP = {"mocap": {"up_axis": "y", "yaw_deg": 90.0, "offset_m": [0.1, 0.2, 0.0],
                   "bodies": {"hat": "h0", "Helmet 2": "h1"}}}  # fmt: skip
MOCAP_TEXT = (
    b'[mocap]\nup_axis = "y"\nyaw_deg = 90.0\noffset_m = [0.1, 0.2, 0.0]\n'
    b'[mocap.bodies]\nhat = "h0"\n"Helmet 2" = "h1"\n'
)


def _toml(value: object) -> str:
    """A TOML value for the few types the mutations produce (others: a string of their repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value) if abs(value) < 10**4000 else "0"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(
            value
        ) else repr(value)  # fmt: skip
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    return '"' + str(value).encode("unicode_escape").decode().replace('"', '\\"') + '"'


def _key(k: str) -> str:
    return '"' + k.encode("unicode_escape").decode().replace('"', '\\"') + '"'


def mocap_invariants(cfg: MocapConfig) -> None:
    t = cfg.transform
    assert t.up_axis in ("y", "z") and math.isfinite(t.yaw_deg)
    assert len(t.offset_m) == 3 and all(math.isfinite(v) for v in t.offset_m)
    assert all(isinstance(k, str) and _ID.match(v) for k, v in cfg.bodies.items())
    assert all(math.isfinite(v) for v in t.position([1.0, 2.0, 3.0]))


def _mocap_property(path, overrides) -> None:
    try:
        cfg = load_mocap_config(path, overrides)
    except InputError as exc:
        assert_clean_rejection(exc, InputError, "mocap")
    else:
        mocap_invariants(cfg)


@fuzz_settings(80)
@given(
    st.sampled_from(["up_axis", "yaw_deg", "offset_m", "bodies", "extra", "mocap"]),
    json_values,
)
@example("yaw_deg", 10**400)
@example("offset_m", [0, 0, 10**400])
@example("offset_m", "abc")
@example("offset_m", 5)
@example("mocap", [1, 2])
@example("up_axis", ["z"])
def test_mocap_config_tables(tmp_path_factory, key, value):
    path = tmp_path_factory.getbasetemp() / "mocap.toml"
    if key == "mocap":
        text = f"mocap = {_toml(value)}\n"
    else:
        table = {**MOCAP["mocap"], key: value}
        text = "[mocap]\n" + "".join(f"{_key(k)} = {_toml(v)}\n" for k, v in table.items())
    path.write_text(text, encoding="utf-8")
    _mocap_property(path, {})
    _mocap_property(None, {key: value})  # the same values as flag overrides


@fuzz_settings(120)
@given(edits)
@example([("set", 0.5, b"\xff\xfe", 0)])  # not UTF-8
def test_mocap_config_files_mutated(tmp_path_factory, es):
    path = tmp_path_factory.getbasetemp() / "mocap-mutated.toml"
    path.write_bytes(mutate(MOCAP_TEXT, es))
    _mocap_property(path, {})


# ----------------------------------------------------------------------------- SITL flag values

_numberish = st.one_of(
    st.floats().map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "", " ", "0x1", "1_0", "\u0661", "1e-400"]),
    st.integers().map(str),
    st.text(max_size=5),
)


@fuzz_settings(100)
@given(st.lists(_numberish, max_size=8).map(",".join) | st.text(max_size=30))
@example("-2,1.66,-1.04,2.62,0,1e309")
@example("1,0,0,1,0,1")
def test_geofence_and_vec3_flags(text):
    try:
        g = Geofence.parse(text)
    except SitlError as exc:
        assert_clean_rejection(exc, SitlError, "geofence")
    else:
        for lo, hi in (g.x_m, g.y_m, g.z_m):
            assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
    try:
        v = parse_vec3(text, "--start")
    except SitlError as exc:
        assert_clean_rejection(exc, SitlError, "--start")
    else:
        assert len(v) == 3 and all(isinstance(x, float) and math.isfinite(x) for x in v)


@fuzz_settings(150)
@given(
    st.tuples(
        st.sampled_from(["udpin", "udpout", "udp", "tcp", "", "UDPIN"]),
        st.sampled_from(["127.0.0.1", "", "::1", "[::1]", "a:b"]) | st.text(max_size=8),
        _numberish | st.integers(-5, 70000).map(str),
    ).map(":".join)
    | st.text(max_size=30)
)
@example("udpin:127.0.0.1:99999999999999999999999")
@example("udpin:127.0.0.1:\u0661\u0662")
def test_mavlink_url_flag(url):
    try:
        scheme, host, port = parse_url(url)
    except SitlError as exc:
        assert_clean_rejection(exc, SitlError, "MAVLink URL")
    else:
        assert scheme in ("udpin", "udpout") and host and 0 < port < 65536


def test_mocap_regressions_found_by_fuzzing(tmp_path):
    """Each was a crash: UnicodeDecodeError, TypeError, OverflowError, a bare ValueError."""
    cases = [
        (b'[mocap]\nup_axis = "\xff"\n', "not UTF-8"),
        (b"mocap = [1, 2]\n", "must be a table"),
        (b"[mocap]\nyaw_deg = 1" + b"0" * 400 + b"\n", "must be numbers"),
        (b"[mocap]\nyaw_deg = " + b"9" * 5000 + b"\n", "not TOML"),
    ]
    for data, reason in cases:
        path = tmp_path / "m.toml"
        path.write_bytes(data)
        try:
            load_mocap_config(path, {})
        except InputError as exc:
            assert_clean_rejection(exc, InputError, reason)
        else:
            raise AssertionError(f"accepted {data[:40]!r}")
    mocap_invariants(load_mocap_config(None, {}))
