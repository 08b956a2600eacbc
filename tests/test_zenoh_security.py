"""Zenoh TLS with mutual authentication and access control, on 127.0.0.1 with throwaway certs.

The companion side is the shipped ``secure-companion`` config (only the port changed), opened
with the daemon's own ``open_session`` and ``PoseIntake``; the bridge is ``wary mocap-bridge
--tls-dir``.  Attackers: a peer with a certificate from the same CA but another common name
(ACL), no client certificate (mTLS), a certificate from another CA that claims the bridge's
name, and plain tcp.  See docs/zenoh-security.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import os
import stat
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion.config import CONFIG_DIR, load_config
from companion.intake import GoalIntake, PoseIntake
from companion.messages import (
    GoalMessage,
    PoseMessage,
    decode_pose,
    encode_goal,
    encode_pose,
    goal_key,
    pose_key,
)
from companion.zenoh_io import (
    Publisher,
    ReceiveQueue,
    Subscriber,
    ZenohSettings,
    build_config,
    check_tls,
    open_session,
)
from tests.netutil import free_port, wait_until
from tools.certs import CA_COMMON_NAME, ROLES, make_lab_certs
from tools.cli import main as wary_main
from tools.walkgen import generate

x509 = pytest.importorskip("cryptography.x509", reason="needs the cryptography test extra")
NOW = datetime.datetime.now(datetime.UTC)
CERTS = "wary-certs"  # the directory name secure-companion.toml's relative paths use


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """A lab directory: wary-certs/ (the lab CA) and other-ca/ (an attacker's CA, same CNs)."""
    root = tmp_path_factory.mktemp("lab")
    make_lab_certs(root / CERTS, NOW)
    make_lab_certs(root / "other-ca", NOW)
    return root


def start_companion(settings: ZenohSettings, room) -> SimpleNamespace:
    """A companion session with the daemon's PoseIntake and a raw tap on wary/humans/**."""
    session = open_session(settings)
    accepted: list[tuple[str, float, np.ndarray]] = []
    intake = PoseIntake(session, room, lambda pid, t, xy: accepted.append((pid, t, xy)))
    raw = ReceiveQueue()  # everything that reaches the companion on wary/humans/**, unvalidated
    taps = [intake, Subscriber(session, "wary/humans/**", raw)]
    ep = settings.listen[0] if settings.listen else settings.connect[0]
    return SimpleNamespace(
        ep=ep, session=session, intake=intake, accepted=accepted, raw=raw, taps=taps, room=room
    )


def stop_companion(c: SimpleNamespace) -> None:
    for tap in c.taps:
        tap.close()
    c.session.close()


@pytest.fixture
def companion(lab, monkeypatch):
    """The shipped secure config, run from the lab directory, listening on a free port."""
    monkeypatch.chdir(lab)
    cfg = load_config("secure-companion")
    ep = f"tls/127.0.0.1:{free_port()}"
    c = start_companion(dataclasses.replace(cfg.zenoh, listen=(ep,)), cfg.scenario.room)
    yield c
    stop_companion(c)


def peer(ep: str, certs: Path | None, role: str | None, mode: str = "peer", **tls) -> ZenohSettings:
    """Settings of a connecting session presenting ``certs/role`` (None: no client cert)."""
    section: dict = {"root_ca_certificate": str((certs or Path(CERTS)) / "ca.pem")}
    if role is not None:
        section |= {
            "enable_mtls": True,
            "connect_certificate": str(certs / f"{role}.pem"),
            "connect_private_key": str(certs / f"{role}.key"),
        }
    section |= tls
    return ZenohSettings(mode=mode, connect=(ep,), json5={"transport/link/tls": section})


def connected(listener, other) -> bool:
    """Whether ``other`` has a session with ``listener`` (a client lists it among its peers)."""
    zids = {str(z) for z in (*other.info.peers_zid(), *other.info.routers_zid())}
    return str(listener.info.zid()) in zids


# -- certificates --------------------------------------------------------------------------------


def test_lab_certificates_chain_names_and_key_modes(lab):
    d = lab / CERTS
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert ca.subject.rfc4514_string() == f"CN={CA_COMMON_NAME}"
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for stem, cn in ROLES.items():
        cert = x509.load_pem_x509_certificate((d / f"{stem}.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={cn}"
        cert.verify_directly_issued_by(ca)  # raises if not signed by the lab CA
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        days = (cert.not_valid_after_utc - NOW).total_seconds() / 86400
        assert 29.99 < days <= 30.0
        assert stat.S_IMODE(os.stat(d / f"{stem}.key").st_mode) == 0o600
    other = x509.load_pem_x509_certificate((lab / "other-ca" / "bridge.pem").read_bytes())
    with pytest.raises(Exception):  # noqa: B017 - cryptography raises InvalidSignature/ValueError
        other.verify_directly_issued_by(ca)


def test_make_certs_cli_writes_extra_hosts_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "certs"
    assert wary_main(["mocap-bridge", "--make-certs", str(out), "--cert-host", "192.168.1.20"]) == 0
    assert "CN wary-bridge" in capsys.readouterr().out
    cert = x509.load_pem_x509_certificate((out / "companion.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    ips = {str(i) for i in san.get_values_for_type(x509.IPAddress)}
    assert ips == {"127.0.0.1", "192.168.1.20"}
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{s}{e}" for s in ("ca", *ROLES) for e in (".pem", ".key")
    )
    assert wary_main(["mocap-bridge", "--make-certs", str(out)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"hosts": ()}, "at least one host"),
        ({"hosts": ("bad host!",)}, "neither an IP address nor a DNS name"),
        ({"days": 0}, "1-3650 days"),
        ({"days": True}, "1-3650 days"),
        ({"roles": {"ca": "x"}}, "bad certificate role"),
        ({"roles": {"bridge": "a b"}}, "bad certificate role"),
    ],
)
def test_make_certs_garbage(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_lab_certs(tmp_path / "c", NOW, **kwargs)


def test_make_certs_naive_time_and_file_as_dir(tmp_path):
    with pytest.raises(ValueError, match="timezone-aware"):
        make_lab_certs(tmp_path / "c", datetime.datetime(2026, 1, 1))
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        make_lab_certs(tmp_path / "f", NOW)


# -- the real thing on loopback ------------------------------------------------------------------


def replay_while_rogue_injects(c: SimpleNamespace, rogue, ep: str, *bridge_args: str) -> int:
    """Run ``wary mocap-bridge --tls-dir`` for 2.5 s while ``rogue`` puts a fake h0 and an
    ``intruder`` pose every 20 ms; returns how many rounds the rogue put."""
    argv = ["mocap-bridge", "--generate", "straight", "--tls-dir", CERTS, "--connect", ep]
    argv += ["--duration", "2.5", "--quiet", "--wait-subscriber", "10", *bridge_args]
    codes: list[int] = []
    bridge = threading.Thread(target=lambda: codes.append(wary_main(argv)), daemon=True)
    bridge.start()
    fake_xy = (-1.5, -0.5)  # inside the room, > 1 m from the bridge's straight walk
    inject = Publisher(rogue)
    rounds = 0
    deadline = time.monotonic() + 30.0
    while bridge.is_alive() and time.monotonic() < deadline:
        now_s = time.time()
        for pid in ("h0", "intruder"):
            inject.put(pose_key(pid), encode_pose(PoseMessage(pid, now_s, rounds, (*fake_xy, 1.7))))
        rounds += 1
        c.intake.poll()
        time.sleep(0.02)
    bridge.join(5.0)
    assert codes == [0]
    time.sleep(0.3)  # let the last of the bridge's poses land
    c.intake.poll()
    return rounds


def assert_only_the_bridge_got_through(c: SimpleNamespace, rounds: int) -> None:
    assert rounds > 50  # the rogue really kept trying during the replay
    raw = c.raw.drain()
    assert {k for k, _, _ in raw} == {"wary/humans/h0/pose"}
    walk_xy = generate("straight", seed=0, person_id="h0").xy_m
    for _, payload, _ in raw:
        xy = np.array(decode_pose(payload).p_room_m[:2])
        assert np.min(np.linalg.norm(walk_xy - xy, axis=1)) < 1e-9  # one of the bridge's samples
    assert len(c.accepted) >= 30  # 2.5 s of a 20 Hz walk, validated by the intake
    assert {pid for pid, _, _ in c.accepted} == {"h0"}
    assert "intruder" not in c.intake.last_accepted


def assert_link_is_up(c: SimpleNamespace, other) -> None:
    """``other`` is connected and authenticated: the drone's state, which the ACL allows
    everyone, reaches it."""
    seen = ReceiveQueue()
    sub = Subscriber(other, "wary/drones/**", seen)
    state = Publisher(c.session)

    def state_arrives() -> bool:
        state.put("wary/drones/d0/state", b'{"phase": "test"}')
        return len(seen) > 0

    assert wait_until(state_arrives, 10.0, 0.05)
    assert seen.get(0.0)[0] == "wary/drones/d0/state"
    sub.close()
    state.close()


@pytest.mark.network
def test_only_the_bridge_certificate_may_publish_poses(lab, companion):
    """(a) A peer whose certificate is from the lab CA but says CN wary-viewer connects, sees
    the drone's state, and puts poses all along the bridge's replay: none reaches the companion,
    while every pose the companion accepts is one of the bridge's walk."""
    rogue = open_session(peer(companion.ep, lab / CERTS, "viewer"))
    try:
        assert wait_until(lambda: connected(companion.session, rogue), 10.0)
        assert_link_is_up(companion, rogue)
        rounds = replay_while_rogue_injects(companion, rogue, companion.ep)
    finally:
        rogue.close()
    assert_only_the_bridge_got_through(companion, rounds)


def start_router_and_companion() -> tuple[str, object, SimpleNamespace]:
    """A router with the shipped secure-router.json5 on a free port (run from the lab
    directory), and the secure companion as its client: (endpoint, router, companion)."""
    ep = f"tls/127.0.0.1:{free_port()}"
    router = open_session(
        ZenohSettings(
            mode="router", listen=(ep,), config_file=str(CONFIG_DIR / "secure-router.json5")
        )
    )
    cfg = load_config("secure-companion")
    client = ZenohSettings(
        mode="client",
        connect=(ep,),
        json5={"transport/link/tls": dict(cfg.zenoh.json5["transport/link/tls"])},
    )
    return ep, router, start_companion(client, cfg.scenario.room)


@pytest.mark.network
def test_a_router_in_between_enforces_the_rule(lab, monkeypatch):
    """Behind a router the companion sees the router's certificate, not the bridge's: the
    shipped secure-router.json5 enforces the rule there (with its egress allow), and the
    companion, a client of the router, gets the bridge's poses only."""
    monkeypatch.chdir(lab)
    ep, router, c = start_router_and_companion()
    rogue = open_session(peer(ep, lab / CERTS, "viewer", mode="client"))
    try:
        assert wait_until(lambda: connected(router, rogue), 10.0)
        assert_link_is_up(c, rogue)
        rounds = replay_while_rogue_injects(c, rogue, ep, "--mode", "client")
    finally:
        rogue.close()
        stop_companion(c)
        router.close()
    assert_only_the_bridge_got_through(c, rounds)


def goals_received(c: SimpleNamespace, sender, goal_enu_m: tuple[float, float, float]) -> list:
    """``sender`` puts a goal for d0 every 20 ms for 1.5 s; the goals the companion's
    GoalIntake (the daemon's) accepted meanwhile."""
    goals = GoalIntake(c.session, "d0", c.room)
    pub = Publisher(sender)
    got = []
    try:
        for _ in range(75):
            pub.put(goal_key("d0"), encode_goal(GoalMessage(goal_enu_m)))
            time.sleep(0.02)
            new = goals.poll()
            if new is not None:
                got.append(new.p_room_m)
        time.sleep(0.3)
        new = goals.poll()
        if new is not None:
            got.append(new.p_room_m)
    finally:
        pub.close()
        goals.close()
    return got


def viewer_then_operator_goals(
    lab: Path, c: SimpleNamespace, listener, ep: str | None = None, mode: str = "peer"
) -> tuple[list, list]:
    """A viewer, then an operator, connect to ``listener`` (the companion or a router) and put
    goals (``goals_received``): the goals the companion accepted from each."""
    ep = ep or c.ep
    viewer = open_session(peer(ep, lab / CERTS, "viewer", mode=mode))
    operator = open_session(peer(ep, lab / CERTS, "operator", mode=mode))
    try:
        for other in (viewer, operator):
            assert wait_until(lambda o=other: connected(listener, o), 10.0)
            assert_link_is_up(c, other)
        return (
            goals_received(c, viewer, (1.0, -0.5, 1.0)),
            goals_received(c, operator, (-1.0, 0.5, 1.2)),
        )
    finally:
        viewer.close()
        operator.close()


@pytest.mark.network
def test_only_the_operator_certificate_may_set_the_goal(lab, companion):
    """A viewer's certificate (from the lab CA, CN wary-viewer) may watch the drone but not set
    its goal: 75 goals it puts reach nobody, while the operator's (CN wary-operator) do."""
    from_viewer, from_operator = viewer_then_operator_goals(lab, companion, companion.session)
    assert from_viewer == [], from_viewer
    assert from_operator and set(from_operator) == {(-1.0, 0.5, 1.2)}


@pytest.mark.network
def test_behind_the_router_only_the_operator_may_set_the_goal(lab, monkeypatch):
    """The shipped secure-router.json5: the companion (a client of the router) gets the
    operator's goals and none of the viewer's; the viewer still gets the drone's state."""
    monkeypatch.chdir(lab)
    ep, router, c = start_router_and_companion()
    try:
        from_viewer, from_operator = viewer_then_operator_goals(lab, c, router, ep, "client")
    finally:
        stop_companion(c)
        router.close()
    assert from_viewer == [], from_viewer
    assert from_operator and set(from_operator) == {(-1.0, 0.5, 1.2)}


@pytest.mark.network
@pytest.mark.parametrize(
    "attacker",
    [
        "no-client-cert",  # (b) mTLS: the listener demands a certificate
        "other-ca-claims-bridge-cn",  # (c) a self-made CA cannot mint a wary-bridge certificate
        "plain-tcp",  # (d) no TLS at all on the TLS port
    ],
)
def test_unauthenticated_clients_cannot_connect(lab, companion, attacker):
    # control: in the same (client) mode, the bridge's real certificate connects
    ok = open_session(peer(companion.ep, Path(CERTS), "bridge", mode="client"))
    try:
        assert wait_until(lambda: connected(companion.session, ok), 10.0)
    finally:
        ok.close()
    assert wait_until(lambda: not list(companion.session.info.peers_zid()), 10.0)
    if attacker == "no-client-cert":
        settings = peer(companion.ep, Path(CERTS), None, mode="client")
    elif attacker == "other-ca-claims-bridge-cn":
        # trusts the lab CA (its certificate is public) but presents its own CA's wary-bridge
        settings = peer(
            companion.ep,
            lab / "other-ca",
            "bridge",
            mode="client",
            root_ca_certificate=str(lab / CERTS / "ca.pem"),
        )
    else:
        settings = ZenohSettings(mode="client", connect=(companion.ep.replace("tls/", "tcp/"),))
    with pytest.raises(ValueError, match="cannot open zenoh session.*Unable to connect"):
        open_session(settings)
    assert list(companion.session.info.peers_zid()) == []
    companion.intake.poll()
    assert companion.raw.drain() == [] and companion.accepted == []


@pytest.mark.network
def test_peer_without_client_cert_never_joins(lab, companion):
    """(b) in peer mode: the session opens (zenoh keeps retrying) but never joins, and its
    poses never arrive, while a bridge-certified peer joins within the same wait."""
    lone = open_session(peer(companion.ep, Path(CERTS), None))
    good = open_session(peer(companion.ep, Path(CERTS), "bridge"))
    try:
        assert wait_until(lambda: connected(companion.session, good), 10.0)
        pub = Publisher(lone)
        for i in range(20):
            pub.put(pose_key("h0"), encode_pose(PoseMessage("h0", time.time(), i, (0, 0, 1.7))))
            time.sleep(0.02)
        assert not connected(companion.session, lone)
        assert companion.raw.drain() == []
    finally:
        lone.close()
        good.close()


# -- garbage -------------------------------------------------------------------------------------


def write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def tls_settings(ep: str = "tls/127.0.0.1:1", **tls) -> ZenohSettings:
    return ZenohSettings(listen=(ep,), json5={"transport/link/tls": tls})


def test_tls_file_garbage_is_one_clear_error(lab, tmp_path):
    d = lab / CERTS
    good = {
        "root_ca_certificate": str(d / "ca.pem"),
        "listen_certificate": str(d / "companion.pem"),
        "listen_private_key": str(d / "companion.key"),
    }
    check_tls(build_config(tls_settings(**good)))  # the good one passes
    cases = [
        ({"root_ca_certificate": str(tmp_path / "nope.pem")}, "root_ca_certificate: cannot read"),
        ({"listen_certificate": str(tmp_path)}, "listen_certificate: cannot read"),
        ({"listen_certificate": write(tmp_path / "e.pem", "")}, "holds no PEM CERTIFICATE"),
        ({"listen_private_key": str(d / "companion.pem")}, "holds no PEM PRIVATE KEY"),
        ({"root_ca_certificate": str(d / "ca.key")}, "holds no PEM CERTIFICATE"),
        ({"listen_private_key": write(tmp_path / "b", "\x00\xff")}, "holds no PEM PRIVATE KEY"),
        ({"listen_certificate": None}, "listen_certificate required for the tls/ endpoints"),
        ({"root_ca_certificate": None}, "root_ca_certificate required"),
    ]
    for change, match in cases:
        tls = {k: v for k, v in (good | change).items() if v is not None}
        with pytest.raises(ValueError, match=match):
            open_session(tls_settings(**tls))


def test_mtls_connect_without_client_key_is_refused_before_opening(lab):
    d = lab / CERTS
    s = ZenohSettings(
        connect=("tls/127.0.0.1:1",),
        json5={
            "transport/link/tls": {
                "root_ca_certificate": str(d / "ca.pem"),
                "enable_mtls": True,
                "connect_certificate": str(d / "bridge.pem"),
            }
        },
    )
    with pytest.raises(ValueError, match="connect_private_key required"):
        open_session(s)


def test_mismatched_key_is_zenohs_error_wrapped(lab):
    d = lab / CERTS
    s = tls_settings(
        f"tls/127.0.0.1:{free_port()}",
        root_ca_certificate=str(d / "ca.pem"),
        listen_certificate=str(d / "companion.pem"),
        listen_private_key=str(d / "bridge.key"),  # a real key, not this certificate's
    )
    with pytest.raises(ValueError, match="cannot open zenoh session"):
        open_session(s)


def test_shipped_secure_config_without_certs_names_the_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_config("secure-companion")
    with pytest.raises(ValueError, match=r"root_ca_certificate: cannot read wary-certs/ca\.pem"):
        open_session(dataclasses.replace(cfg.zenoh, listen=(f"tls/127.0.0.1:{free_port()}",)))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--tls-ca", "ca.pem"], "--tls-dir, or all of --tls-ca, --tls-cert and --tls-key"),
        (["--tls-dir", "/nonexistent/certs"], "root_ca_certificate: cannot read /nonexistent"),
        (["--cert-host", "10.0.0.1"], "--cert-host goes with --make-certs"),
    ],
)
def test_bridge_tls_flag_errors_are_one_line(capsys, argv, match):
    assert wary_main(["mocap-bridge", "--generate", "straight", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("wary mocap-bridge: error:") and match in err[-1]
