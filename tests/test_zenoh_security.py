"""The TLS and access-control examples in deploy/zenoh/, run as shipped.

Only the endpoints (free loopback ports) and the file paths (certificates made here with
openssl, a user dictionary in tmp_path) are replaced; every other setting is the file's.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from helpers import free_port

from rise_serve.client.config import ClientConfig
from rise_serve.client.transports import make_transport
from rise_serve.protocol.transport import TransportError

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
KEY = "rise/secure/replica/one/infer"


def shipped(name: str, endpoints: tuple[str, str], **settings: object) -> zenoh.Config:
    """deploy/zenoh/<name> with its endpoints and the given settings replaced."""
    config = zenoh.Config.from_file(str(ZENOH_DIR / name))
    config.insert_json5(endpoints[0], json.dumps([endpoints[1]]))
    for key, value in settings.items():
        config.insert_json5(key.replace(".", "/"), json.dumps(value))
    return config


def answer(session: zenoh.Session, key: str, body: bytes) -> zenoh.Queryable:
    return session.declare_queryable(key, lambda q: (q.reply(key, body), q.drop()))


def ask(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=3) if r.ok is not None]


def ask_until_answered(session: zenoh.Session, key: str, timeout: float = 10) -> list[bytes]:
    """Ask until an answer comes: a queryable declared a moment ago may not have reached the router."""
    deadline = time.monotonic() + timeout
    while not (replies := ask(session, key)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return replies


@pytest.fixture(scope="module")
def certificates(tmp_path_factory) -> Path:
    """A CA, a router certificate for localhost and a client certificate, EC P-256."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed: no certificates for the TLS example")
    folder = tmp_path_factory.mktemp("tls")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=folder, check=True, capture_output=True, timeout=60)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    run("req", "-x509", *ec, "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "2", "-subj", "/CN=rise-test-ca")
    for name in ("router", "client"):
        run("req", *ec, "-keyout", f"{name}-key.pem", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        (folder / f"{name}.ext").write_text(
            "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n"
        )
        run(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext",
        )  # fmt: skip
    return folder


def test_tls_router_accepts_clients_with_a_certificate_and_refuses_others(certificates):
    port = free_port()
    tls = "transport.link.tls"
    router = zenoh.open(
        shipped(
            "router-tls.json5",
            ("listen/endpoints", f"tls/127.0.0.1:{port}"),
            **{
                f"{tls}.root_ca_certificate": str(certificates / "ca.pem"),
                f"{tls}.listen_private_key": str(certificates / "router-key.pem"),
                f"{tls}.listen_certificate": str(certificates / "router.pem"),
            },
        )
    )
    client_files = {
        f"{tls}.root_ca_certificate": str(certificates / "ca.pem"),
        f"{tls}.connect_private_key": str(certificates / "client-key.pem"),
        f"{tls}.connect_certificate": str(certificates / "client.pem"),
    }
    endpoint = ("connect/endpoints", f"tls/localhost:{port}")  # the name in the router's certificate
    sessions = []
    try:
        server = zenoh.open(shipped("client-tls.json5", endpoint, **client_files))
        robot = zenoh.open(shipped("client-tls.json5", endpoint, **client_files))
        sessions += [server, robot]
        answer(server, KEY, b"over-tls")
        assert ask_until_answered(robot, KEY) == [b"over-tls"]
        # no client certificate: the router's mutual TLS refuses the connection
        anonymous = shipped(
            "client-tls.json5",
            endpoint,
            **{
                f"{tls}.root_ca_certificate": str(certificates / "ca.pem"),
                f"{tls}.enable_mtls": False,
                f"{tls}.connect_private_key": None,
                f"{tls}.connect_certificate": None,
            },
        )
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(anonymous))
        # plain TCP to a TLS-only router gets nowhere either
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(shipped("client.json5", ("connect/endpoints", f"tcp/127.0.0.1:{port}"))))
    finally:
        for session in sessions:
            session.close()
        router.close()


def test_access_control_lets_replicas_serve_robots_query_and_nobody_else_in(tmp_path):
    users = tmp_path / "zenoh-users.txt"
    users.write_text("rise-serve:replica-secret\nrobot:robot-secret\n")
    port = free_port()
    router = zenoh.open(
        shipped(
            "router-acl.json5",
            ("listen/endpoints", f"tcp/127.0.0.1:{port}"),
            **{"transport.auth.usrpwd.dictionary_file": str(users)},
        )
    )
    endpoint = ("connect/endpoints", f"tcp/127.0.0.1:{port}")

    def login(user: str, password: str) -> zenoh.Session:
        auth = {"transport.auth.usrpwd.user": user, "transport.auth.usrpwd.password": password}
        return zenoh.open(shipped("client-auth.json5", endpoint, **auth))

    sessions = []
    try:
        replica, robot, other_robot = login("rise-serve", "replica-secret"), login("robot", "robot-secret"), None
        sessions += [replica, robot]
        # tokens (and, kept here too, queryables) live as long as their Python objects
        kept: list[object] = [answer(replica, KEY, b"real")]
        tokens = [replica.liveliness().declare_token("rise/secure/alive/one")]
        # a robot's session tries to pose as a replica: the router drops its queryable and token
        impostor = "rise/secure/replica/two/infer"
        kept.append(answer(robot, impostor, b"fake"))
        tokens.append(robot.liveliness().declare_token("rise/secure/alive/two"))
        # outside rise/** nothing passes, even for a replica
        kept.append(answer(replica, "other/service", b"leak"))
        other_robot = login("robot", "robot-secret")
        sessions.append(other_robot)
        assert ask_until_answered(other_robot, KEY) == [b"real"]
        time.sleep(0.5)  # the impostor's declarations were made before the real one's answer; give them time too
        assert ask(other_robot, impostor) == []
        alive = [str(r.ok.key_expr) for r in other_robot.liveliness().get("rise/secure/alive/*", timeout=3) if r.ok]
        assert alive == ["rise/secure/alive/one"]
        assert ask(other_robot, "other/service") == []
        with pytest.raises(zenoh.ZError):
            sessions.append(login("robot", "wrong"))
        # a RiseClient's transport starts from the shipped file (ClientConfig.zenoh_config), endpoint replaced
        robot_file = tmp_path / "robot-auth.json5"
        robot_file.write_text((ZENOH_DIR / "client-auth.json5").read_text().replace("change-me", "robot-secret"))
        config = ClientConfig(endpoint=f"tcp/127.0.0.1:{port}", key_prefix="rise/secure/replica/one")
        transport = make_transport(replace(config, zenoh_config=str(robot_file)))
        try:
            assert transport.infer(b"frame", 10) == b"real"
        finally:
            transport.close()
        with pytest.raises(TransportError, match="cannot open a zenoh session"):
            make_transport(config)  # without the file: no user, refused by the router
        for token in tokens:
            token.undeclare()
    finally:
        for session in sessions:
            session.close()
        router.close()
