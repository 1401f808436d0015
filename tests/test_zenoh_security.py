"""The README's "several machines" set-up, on loopback: ``adaptor serve`` listening on a TLS
endpoint with mutual TLS and zenoh access control from ``zenoh.config_file``. The operator's
certificate (common name ``operator``) may command and stream; a certificate from the same CA
with another name connects but is denied everything; a client without a certificate does not
get in at all."""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from controller.ros_msgs import encode_pose_stamped
from drivers import Pose

REPO = Path(__file__).resolve().parents[1]
ROBOT = "piper-tls"

# What the operator may do on this robot's keys; everything else is denied by default.
ACL = {
    "enabled": True,
    "default_permission": "deny",
    "rules": [{
        "id": "operator", "permission": "allow", "flows": ["ingress", "egress"],
        "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                     "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        "key_exprs": [f"adaptor/{ROBOT}/**"],
    }],
    "subjects": [{"id": "operator", "cert_common_names": ["operator"]}],
    "policies": [{"rules": ["operator"], "subjects": ["operator"]}],
}  # fmt: skip


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _certificates(folder: Path, names: tuple[str, ...]) -> None:
    """A CA and, per name, a key and a certificate it signed for 127.0.0.1 (PEM files)."""
    now = datetime.datetime.now(datetime.timezone.utc)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=1))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("adaptor-test-ca")).issuer_name(_name("adaptor-test-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(valid[0]).not_valid_after(valid[1])
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))  # fmt: skip
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    for cn in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(valid[0]).not_valid_after(valid[1])
                .add_extension(san, critical=False).sign(ca_key, hashes.SHA256()))  # fmt: skip
        (folder / f"{cn}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (folder / f"{cn}.key").write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))  # fmt: skip


def _tls(folder: Path, cn: str | None) -> dict:
    tls: dict = {"root_ca_certificate": str(folder / "ca.pem")}
    if cn is not None:
        tls.update(listen_private_key=str(folder / f"{cn}.key"), listen_certificate=str(folder / f"{cn}.pem"),
                   connect_private_key=str(folder / f"{cn}.key"), connect_certificate=str(folder / f"{cn}.pem"),
                   enable_mtls=True)  # fmt: skip
    return tls


def _client(folder: Path, endpoint: str, cn: str | None) -> zenoh.Session:
    conf = zenoh.Config()
    for key, value in {"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                       "listen/endpoints": [], "connect/endpoints": [endpoint],
                       "transport/link/tls": _tls(folder, cn)}.items():  # fmt: skip
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


def _ask(session: zenoh.Session, request: dict, timeout_s: float = 2.0) -> dict | None:
    for reply in session.get(f"adaptor/{ROBOT}/command", payload=json.dumps(request).encode(), timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """``adaptor serve`` on ``tls/127.0.0.1`` with mTLS and access control; the certificate folder."""
    folder = tmp_path_factory.mktemp("tls")
    _certificates(folder, ("robot", "operator", "intruder"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tls/127.0.0.1:{s.getsockname()[1]}"
    (folder / "zenoh.json5").write_text(json.dumps({"transport": {"link": {"tls": _tls(folder, "robot")}},
                                                    "access_control": ACL}, indent=1))  # fmt: skip
    (folder / "service.yaml").write_text(
        f"robot_config: {REPO / 'config' / 'robots' / 'piper.yaml'}\nname: {ROBOT}\ndevices: virtual\n"
        f"zenoh:\n  listen: ['{endpoint}']\n  config_file: zenoh.json5\n"
        f"storage:\n  data_dir: {folder / 'data'}\nassist:\n  policy: null\n  queue: 'off'\n"
    )
    log = open(folder / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "serve", "--config", str(folder / "service.yaml")],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    operator = _client(folder, endpoint, "operator")
    try:
        deadline = time.monotonic() + 90.0
        while _ask(operator, {"cmd": "status"}, 1.0) is None:
            assert proc.poll() is None and time.monotonic() < deadline, (folder / "serve.log").read_text()
        yield folder, endpoint, operator
    finally:
        operator.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()


def _poses_counted(operator: zenoh.Session) -> int:
    reply = _ask(operator, {"cmd": "status"})
    assert reply is not None and reply["ok"]
    return int(reply["status"]["counters"]["poses"])


def _put_poses(session: zenoh.Session, n: int) -> None:
    pub = session.declare_publisher(f"adaptor/{ROBOT}/teleop/left/pose")
    time.sleep(0.3)
    for _ in range(n):
        pub.put(encode_pose_stamped(Pose(np.array([0.3, 0.2, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]), time.time())))
        time.sleep(0.01)
    time.sleep(0.3)
    pub.undeclare()


def test_the_operators_certificate_may_command_and_stream(secured):
    _, _, operator = secured
    reply = _ask(operator, {"cmd": "status"})
    assert reply is not None and reply["ok"] and reply["status"]["robot"] == ROBOT
    before = _poses_counted(operator)
    _put_poses(operator, 10)
    assert _poses_counted(operator) == before + 10


def test_another_certificate_from_the_same_ca_is_denied_everything(secured):
    folder, endpoint, operator = secured
    intruder = _client(folder, endpoint, "intruder")
    try:
        time.sleep(0.5)
        assert len(list(intruder.info.peers_zid())) == 1  # TLS let it in: the CA signed its certificate
        assert _ask(intruder, {"cmd": "estop", "reason": "not mine to stop"}) is None  # its query is dropped
        before = _poses_counted(operator)
        _put_poses(intruder, 10)
        assert _poses_counted(operator) == before  # its poses never reached the service
        status = _ask(operator, {"cmd": "status"})
        assert status is not None
        # and the e-stop did not happen (a host stall can latch a loop-overrun stop of its own)
        assert not any("estop_request" in line for line in status["status"]["safety"]["faults"]), status
    finally:
        intruder.close()


def test_a_client_without_a_certificate_does_not_get_in(secured):
    folder, endpoint, _ = secured
    anonymous = _client(folder, endpoint, None)
    try:
        time.sleep(0.5)
        assert list(anonymous.info.peers_zid()) == []
        assert _ask(anonymous, {"cmd": "status"}, 1.0) is None
    finally:
        anonymous.close()
