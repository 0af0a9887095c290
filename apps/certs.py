"""``tagvio certs OUTDIR``: TLS certificates, credentials and rendered Zenoh profiles.

The drone <-> ground link goes through one Zenoh router (on the ground station) with TLS,
user/password authentication and access control. This helper makes everything that
deployment needs, with the ``cryptography`` package (no openssl binary):

- ``ca.pem`` / ``ca.key``: a private certificate authority (keep ``ca.key`` off the drone);
- ``router.pem`` / ``router.key``: the router's certificate, signed by the CA, whose subject
  alternative names are ``localhost``, ``router``, ``zenoh``, ``127.0.0.1`` and every
  ``--host`` / ``--ip`` given (the name clients dial must be among them);
- ``<user>.pem`` / ``<user>.key``: one client certificate per user (CN = user), for mTLS;
- ``users.txt``: the router's usrpwd dictionary (``user:password`` per line, random passwords);
- ``zenoh/router.json5`` and ``zenoh/<user>.json5``: the profile templates of
  ``configs/zenoh/`` rendered with absolute paths, the router endpoint and each user's
  password. Give a service its profile with ``TAGVIO_ZENOH_CONFIG=OUTDIR/zenoh/<user>.json5``
  (``tagvio up --certs OUTDIR`` does this from the stack file).

Users and their rights (enforced by the router's ACL in ``configs/zenoh/router.json5``):
``drone`` (camera, sim, px4bridge), ``detector`` (the only one allowed to put detections),
``estimator`` (the only one allowed to put ``vo/main``), ``offboard`` (setpoints only) and
``ground`` (viz, recorder: subscribe only). Every user may publish its Health.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import re
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tagvio.errors import ConfigError

__all__ = ["USERS", "CertBundle", "main", "make_bundle", "render_profile"]

REPO = Path(__file__).resolve().parent.parent
TEMPLATES = REPO / "configs" / "zenoh"

# user -> the profile template it is rendered from (the machine it runs on)
USERS: dict[str, str] = {
    "drone": "drone",
    "detector": "ground",
    "estimator": "ground",
    "offboard": "ground",
    "ground": "ground",
}
DEFAULT_HOSTS = ("localhost", "router", "zenoh")
DEFAULT_IPS = ("127.0.0.1",)


@dataclass(frozen=True)
class CertBundle:
    """Where ``make_bundle`` wrote things."""

    outdir: Path
    ca: Path
    router_cert: Path
    router_key: Path
    users_file: Path
    passwords: dict[str, str]
    profiles: dict[str, Path]


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    path.write_bytes(pem)
    path.chmod(0o600)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "tagvio"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    )


def _make_ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("tagvio CA"))
        .issuer_name(_name("tagvio CA"))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _make_leaf(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    *,
    hosts: Iterable[str],
    ips: Iterable[str],
    server: bool,
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    now = dt.datetime.now(dt.UTC)
    sans: list[x509.GeneralName] = [x509.DNSName(h) for h in hosts]
    for ip in ips:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(ip)))
        except ValueError as err:
            raise ConfigError(f"--ip {ip!r}: not an IP address") from err
    usage = (
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        if server
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    if sans:
        b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


def render_profile(template: Path, values: dict[str, str]) -> str:
    """A profile template with its ``@NAME@`` placeholders replaced (unknown ones are an error)."""
    try:
        text = template.read_text()
    except OSError as err:
        raise ConfigError(f"{template}: cannot read Zenoh profile template: {err.strerror}") from err
    for k, v in values.items():
        text = text.replace(f"@{k}@", v)
    left = sorted(set(re.findall(r"@([A-Z_]+)@", text)))
    if left:
        raise ConfigError(f"{template}: unknown placeholders {left}; known: {sorted(values)}")
    return text


def make_bundle(
    outdir: str | Path,
    *,
    users: Sequence[str] = tuple(USERS),
    hosts: Sequence[str] = (),
    ips: Sequence[str] = (),
    router_endpoint: str = "tls/localhost:7447",
    listen: str = "tls/0.0.0.0:7447",
    days: int = 825,
    templates: Path = TEMPLATES,
    force: bool = False,
) -> CertBundle:
    """Write the CA, router and client certificates, users.txt and rendered profiles to ``outdir``.

    Args:
        outdir: target directory (created; refuses to overwrite a CA unless ``force``).
        users: client users to create (each gets a certificate, a password and a profile).
        hosts: extra DNS names of the router (the name clients dial in ``router_endpoint``).
        ips: extra IP addresses of the router.
        router_endpoint: the endpoint clients connect to, e.g. ``tls/ground.local:7447``.
        listen: the router's listen endpoint.
        days: validity of every certificate.
        templates: directory of the profile templates (``router.json5``, ``drone.json5``, ...).
        force: overwrite an existing bundle.

    Returns:
        The paths and passwords written.
    """
    out = Path(outdir).resolve()
    if (out / "ca.pem").exists() and not force:
        raise ConfigError(
            f"{out}/ca.pem exists; pass --force to make a new CA (clients must then be updated)"
        )
    unknown = [u for u in users if u not in USERS]
    if unknown:
        raise ConfigError(f"unknown users {unknown}; known: {', '.join(USERS)}")
    (out / "zenoh").mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = _make_ca(days)
    _write_key(out / "ca.key", ca_key)
    _write_cert(out / "ca.pem", ca_cert)
    r_key, r_cert = _make_leaf(
        ca_key,
        ca_cert,
        "router",
        hosts=dict.fromkeys([*DEFAULT_HOSTS, *hosts]),
        ips=dict.fromkeys([*DEFAULT_IPS, *ips]),
        server=True,
        days=days,
    )
    _write_key(out / "router.key", r_key)
    _write_cert(out / "router.pem", r_cert)
    passwords = {u: secrets.token_urlsafe(18) for u in users}
    for u in users:
        k, c = _make_leaf(ca_key, ca_cert, u, hosts=(), ips=(), server=False, days=days)
        _write_key(out / f"{u}.key", k)
        _write_cert(out / f"{u}.pem", c)
    users_file = out / "users.txt"
    users_file.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    users_file.chmod(0o600)
    base = {"CERTS": str(out), "ROUTER": router_endpoint, "LISTEN": listen}
    profiles = {"router": out / "zenoh" / "router.json5"}
    profiles["router"].write_text(render_profile(templates / "router.json5", base))
    for u in users:
        p = out / "zenoh" / f"{u}.json5"
        p.write_text(
            render_profile(templates / f"{USERS[u]}.json5", {**base, "USER": u, "PASSWORD": passwords[u]})
        )
        p.chmod(0o600)
        profiles[u] = p
    return CertBundle(
        out, out / "ca.pem", out / "router.pem", out / "router.key", users_file, passwords, profiles
    )


def main(argv: Sequence[str]) -> int:
    """``tagvio certs OUTDIR [--host H] [--ip A] [--router EP] [--users a,b] [--days N] [--force]``."""
    ap = argparse.ArgumentParser(
        prog="tagvio certs",
        description="create a CA, router and client certificates, usrpwd credentials and Zenoh profiles",
    )
    ap.add_argument("outdir", help="directory to write (ca.pem, router.pem, <user>.pem, users.txt, zenoh/)")
    ap.add_argument("--host", action="append", default=[], help="extra DNS name of the router (repeatable)")
    ap.add_argument("--ip", action="append", default=[], help="extra IP address of the router (repeatable)")
    ap.add_argument(
        "--router", default="tls/localhost:7447", help="endpoint clients dial (default tls/localhost:7447)"
    )
    ap.add_argument(
        "--listen", default="tls/0.0.0.0:7447", help="router listen endpoint (default tls/0.0.0.0:7447)"
    )
    ap.add_argument(
        "--users", default=",".join(USERS), help=f"comma-separated users (default {','.join(USERS)})"
    )
    ap.add_argument("--days", type=int, default=825, help="certificate validity in days (default 825)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing bundle")
    a = ap.parse_args(list(argv))
    b = make_bundle(
        a.outdir,
        users=[u for u in a.users.split(",") if u],
        hosts=a.host,
        ips=a.ip,
        router_endpoint=a.router,
        listen=a.listen,
        days=a.days,
        force=a.force,
    )
    print(f"wrote CA, router and {len(b.passwords)} client certificates to {b.outdir}")
    print(f"router:  tagvio run router --config {b.profiles['router']}")
    for u in b.passwords:
        print(f"{u + ':':<10} TAGVIO_ZENOH_CONFIG={b.profiles[u]}")
    print(
        f"keep {b.outdir / 'ca.key'} and {b.users_file} private{'' if os.name != 'posix' else ' (mode 600)'}"
    )
    return 0
