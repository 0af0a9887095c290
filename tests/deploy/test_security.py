"""TLS + user/password authentication + access control through a real router, loopback only.

A ``tagvio certs`` bundle gives the router profile (TLS with client certificates, usrpwd
dictionary, ACL) and one client profile per user. The router runs as ``tagvio run router
--config``; every client is a separate process (tests/deploy/zclient.py) opening its
session from its profile, as the services do with ``TAGVIO_ZENOH_CONFIG``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port
from deploy_helpers import REPO

from apps.certs import USERS, make_bundle

CLIENT = REPO / "tests" / "deploy" / "zclient.py"
V = "tagvio/uav0"


def client(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(CLIENT), *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def finish(p: subprocess.Popen[str], timeout: float = 30.0) -> str:
    out, _ = p.communicate(timeout=timeout)
    return out


@pytest.fixture
def secured(tmp_path: Path):
    port = free_port()
    b = make_bundle(
        tmp_path / "certs", router_endpoint=f"tls/localhost:{port}", listen=f"tls/127.0.0.1:{port}"
    )
    router = subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "run", "router", "--config", str(b.profiles["router"])],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        import socket

        deadline = time.monotonic() + 15
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline and router.poll() is None, "router did not start"
            time.sleep(0.05)
        yield b, port
    finally:
        router.terminate()
        try:
            router.wait(timeout=5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
        assert router.stderr is not None
        router.stderr.close()


def test_bundle_files_and_profiles(tmp_path: Path) -> None:
    """Result: CA, router and per-user certificates chain to the CA; every profile parses in zenoh."""
    import zenoh
    from cryptography import x509

    b = make_bundle(tmp_path / "c", hosts=["ground.local"], ips=["10.200.0.1"])
    ca = x509.load_pem_x509_certificate(b.ca.read_bytes())
    router = x509.load_pem_x509_certificate(b.router_cert.read_bytes())
    router.verify_directly_issued_by(ca)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "ground.local"} <= set(san.get_values_for_type(x509.DNSName))
    assert "10.200.0.1" in {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    for u in USERS:
        cert = x509.load_pem_x509_certificate((b.outdir / f"{u}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == u
        zenoh.Config.from_file(str(b.profiles[u]))
    zenoh.Config.from_file(str(b.profiles["router"]))
    lines = dict(line.split(":", 1) for line in b.users_file.read_text().splitlines())
    assert lines == b.passwords and len(set(lines.values())) == len(USERS)
    assert (b.outdir / "ca.key").stat().st_mode & 0o077 == 0


@pytest.mark.slow
def test_credentials_and_acl_through_a_real_router(secured) -> None:
    """Steps: a ground subscriber on tagvio/uav0/**; publishers as drone, detector, estimator,
    offboard; clients without credentials, with a wrong password, without TLS.

    Result: clients without valid credentials cannot open a session (so can neither subscribe
    nor publish); with them they can; the ACL delivers each user's allowed keys and drops the
    rest: offboard's setpoints arrive but its pose does not, drone's frames arrive but its
    detections do not, only the detector's detections and the estimator's pose arrive.
    """
    b, port = secured
    prof = {u: str(p) for u, p in b.profiles.items()}
    # refused: no usrpwd credentials, a wrong password, plain TCP to the TLS port, no client certificate
    refused = {
        "no-credentials-sub": client(
            "sub", "--config", prof["ground"], "--key", f"{V}/**", "--override", "transport/auth/usrpwd={}"
        ),
        "no-credentials-pub": client(
            "pub",
            "--config",
            prof["drone"],
            "--key",
            f"{V}/camera/down/image",
            "--override",
            "transport/auth/usrpwd={}",
        ),
        "wrong-password": client(
            "sub",
            "--config",
            prof["ground"],
            "--key",
            f"{V}/**",
            "--override",
            'transport/auth/usrpwd/password="guess"',
        ),
        "plain-tcp": client(
            "sub",
            "--config",
            prof["ground"],
            "--key",
            f"{V}/**",
            "--override",
            f'connect/endpoints=["tcp/127.0.0.1:{port}"]',
        ),
        "no-client-cert": client(
            "sub",
            "--config",
            prof["ground"],
            "--key",
            f"{V}/**",
            "--override",
            "transport/link/tls/connect_certificate=null",
            "--override",
            "transport/link/tls/connect_private_key=null",
        ),
    }
    sub = client("sub", "--config", prof["ground"], "--key", f"{V}/**", "--seconds", "12")
    assert sub.stdout is not None
    for line in sub.stdout:
        if line.startswith("SUBSCRIBED"):
            break
        assert not line.startswith("OPEN failed"), line
    pubs = {
        "drone": client(
            "pub",
            "--config",
            prof["drone"],
            "--tag",
            "drone",
            "--key",
            f"{V}/camera/down/image",
            "--key",
            f"{V}/detections",
        ),
        "detector": client(
            "pub", "--config", prof["detector"], "--tag", "detector", "--key", f"{V}/detections"
        ),
        "estimator": client(
            "pub", "--config", prof["estimator"], "--tag", "estimator", "--key", f"{V}/vo/main"
        ),
        "offboard": client(
            "pub",
            "--config",
            prof["offboard"],
            "--tag",
            "offboard",
            "--key",
            f"{V}/setpoint",
            "--key",
            f"{V}/vo/main",
        ),
        "ground": client("pub", "--config", prof["ground"], "--tag", "ground", "--key", f"{V}/setpoint"),
    }
    outs = {name: finish(p) for name, p in pubs.items()}
    for name, out in outs.items():
        assert "OPEN ok" in out and "PUT" in out, (name, out)
    for name, p in refused.items():
        out = finish(p)
        assert "OPEN failed" in out and p.returncode == 3, (name, out)
    sub.terminate()
    rest, _ = sub.communicate(timeout=10)
    got: dict[tuple[str, str], int] = {}
    for m in re.finditer(r"^RECV (\S+) \"(\w+):\d+\"$", rest, re.M):
        k = (m.group(1).removeprefix(V + "/"), m.group(2))
        got[k] = got.get(k, 0) + 1
    assert got == {
        ("camera/down/image", "drone"): 10,
        ("detections", "detector"): 10,
        ("vo/main", "estimator"): 10,
        ("setpoint", "offboard"): 10,
    }, got
