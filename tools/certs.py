"""Throwaway certificates for a lab's Zenoh TLS with mutual authentication (mTLS).

``wary mocap-bridge --make-certs DIR`` (or ``python -m tools.certs DIR``) writes one CA and a
certificate per role, each with its private key::

    DIR/ca.pem        DIR/ca.key          the lab CA (keep ca.key off the drone)
    DIR/companion.pem DIR/companion.key   CN wary-companion (the drone's listener)
    DIR/bridge.pem    DIR/bridge.key      CN wary-bridge    (the only one allowed to publish poses)
    DIR/viewer.pem    DIR/viewer.key      CN wary-viewer    (viewers, tools: may subscribe)
    DIR/operator.pem  DIR/operator.key    CN wary-operator  (the only one allowed to set goals)
    DIR/router.pem    DIR/router.key      CN wary-router    (a zenoh router, if the lab runs one)

Every leaf carries the subject alternative names given as ``hosts`` (default ``127.0.0.1`` as an
IP SAN and ``localhost`` as a DNS SAN) and both TLS server and client usage, so any role may
listen or connect; the connecting side checks the listener's name against them
(``verify_name_on_connect``), so add the companion's lab address (``--cert-host``).  Keys are
ECDSA P-256, written mode 0600.  The access-control rule in
companion/configs/secure-companion.toml matches the common names; see docs/zenoh-security.md.

Throwaway means: validity ``days`` (default 30), no revocation, no passphrase.  A lab that keeps
using wary should run its own CA.  Needs the ``cryptography`` package.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import InputError

CA_COMMON_NAME = "wary lab CA"
ROLES = {
    "companion": "wary-companion",
    "bridge": "wary-bridge",
    "viewer": "wary-viewer",
    "operator": "wary-operator",
    "router": "wary-router",
}
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
DEFAULT_DAYS = 30
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_DNS_RE = re.compile(rf"^(?=.{{1,253}}$){_LABEL}(\.{_LABEL})*$")
_CN_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


@dataclass(frozen=True)
class LabCerts:
    """Paths of what :func:`make_lab_certs` wrote: ``cert[role]``, ``key[role]``."""

    dir: Path
    ca_cert: Path
    ca_key: Path
    cert: dict[str, Path]
    key: dict[str, Path]
    common_name: dict[str, str]


def _crypto() -> Any:
    try:
        from cryptography import x509
    except ImportError:  # pragma: no cover - the test extra installs it
        raise InputError(
            "making certificates needs the 'cryptography' package: pip install cryptography "
            "(or use openssl, see docs/zenoh-security.md)"
        ) from None
    return x509


def parse_hosts(hosts: Sequence[str]) -> list[Any]:
    """Host names and IP addresses -> x509 subject alternative names (IP or DNS)."""
    x509 = _crypto()
    if not hosts:
        raise InputError("certificates need at least one host (IP address or DNS name)")
    out: list[Any] = []
    for h in hosts:
        if not isinstance(h, str):
            raise InputError(f"certificate host must be a string, got {h!r}")
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
            continue
        except ValueError:
            pass
        if not _DNS_RE.match(h):
            raise InputError(f"certificate host {h!r} is neither an IP address nor a DNS name")
        out.append(x509.DNSName(h))
    return out


def make_lab_certs(
    out_dir: str | Path,
    now: datetime.datetime,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    days: int = DEFAULT_DAYS,
    roles: dict[str, str] | None = None,
    overwrite: bool = False,
) -> LabCerts:
    """Write a fresh CA and one certificate per role (``roles``: file stem -> common name).

    ``now`` (timezone-aware) is the issue time: validity is ``[now - 1 h, now + days]`` (the hour
    absorbs clock skew between lab machines).  Existing files are refused unless ``overwrite``.
    """
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    roles = dict(ROLES if roles is None else roles)
    if now.tzinfo is None:
        raise InputError("certificate issue time must be timezone-aware")
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 3650:
        raise InputError(f"certificate validity must be 1-3650 days, got {days!r}")
    if not roles:
        raise InputError("no certificate roles to make")
    for stem, cn in roles.items():
        if stem == "ca" or not _CN_RE.match(stem) or not _CN_RE.match(cn):
            raise InputError(f"bad certificate role {stem!r} -> {cn!r} (1-64 of [A-Za-z0-9_.-])")
    sans = x509.SubjectAlternativeName(parse_hosts(hosts))
    out = Path(out_dir)
    stems = ["ca", *roles]
    files = [out / f"{s}{ext}" for s in stems for ext in (".pem", ".key")]
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a directory")
    clash = [str(f) for f in files if f.exists()]
    if clash and not overwrite:
        raise InputError(f"refusing to overwrite {', '.join(clash)} (choose an empty directory)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {out}: {exc.strerror or exc}") from None

    not_before = now - datetime.timedelta(hours=1)
    not_after = now + datetime.timedelta(days=days)

    def name(cn: str) -> Any:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write(stem: str, key: Any, cert: Any) -> tuple[Path, Path]:
        kp, cp = out / f"{stem}.key", out / f"{stem}.pem"
        key_pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        try:
            fd = os.open(kp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(key_pem)
            cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        except OSError as exc:
            raise InputError(f"cannot write {kp} / {cp}: {exc.strerror or exc}") from None
        return cp, kp

    def builder(cn: str, key: Any) -> Any:
        """Subject ``cn``, issued by the lab CA, for ``key``, valid [not_before, not_after]."""
        return (
            x509.CertificateBuilder()
            .subject_name(name(cn))
            .issuer_name(name(CA_COMMON_NAME))
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = (
        builder(CA_COMMON_NAME, ca_key)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_cp, ca_kp = write("ca", ca_key, ca_cert)
    certs: dict[str, Path] = {}
    keys: dict[str, Path] = {}
    for stem, cn in roles.items():
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            builder(cn, key)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(sans, critical=False)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        certs[stem], keys[stem] = write(stem, key, cert)
    return LabCerts(out, ca_cp, ca_kp, certs, keys, dict(roles))


def describe(made: LabCerts) -> str:
    """A few lines saying what was written and how to use it."""
    lines = [f"wrote a throwaway lab CA and certificates to {made.dir}:"]
    lines.append(f"  {made.ca_cert.name} / {made.ca_key.name}  CA '{CA_COMMON_NAME}'")
    for stem, cn in made.common_name.items():
        lines.append(f"  {made.cert[stem].name} / {made.key[stem].name}  CN {cn}")
    lines.append("keep ca.key off the drone; see docs/zenoh-security.md")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.certs", description=__doc__.split("\n")[0])
    p.add_argument("dir", help="output directory (its files must not exist)")
    p.add_argument(
        "--cert-host",
        action="append",
        default=[],
        metavar="HOST",
        help="another IP or DNS name for the certificates (repeat; 127.0.0.1, localhost always)",
    )
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity (days, default 30)")
    args = p.parse_args(argv)
    try:
        made = make_lab_certs(
            args.dir,
            datetime.datetime.now(datetime.UTC),
            hosts=tuple(dict.fromkeys((*DEFAULT_HOSTS, *args.cert_host))),
            days=args.days,
        )
    except InputError as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(describe(made))
    return 0


if __name__ == "__main__":
    sys.exit(main())
