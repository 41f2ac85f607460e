"""TLS: ``baku serve --tls-cert/--tls-key`` serves wss://, the client verifies the certificate (a CA file
or an SSLContext), and neither an unverified nor a plain-text client gets through."""

from __future__ import annotations

import shutil
import ssl
import subprocess

import numpy as np
import pytest

from baku_client import PolicyClient, PolicyError, PolicyUnavailable

TOKEN = "tls-token"
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    """A self-signed certificate for localhost / 127.0.0.1 (EC P-256: quick to make)."""
    d = tmp_path_factory.mktemp("tls")
    crt, key = d / "cert.pem", d / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(crt), "-days", "2", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    return crt, key


@pytest.fixture(scope="module")
def tls_server(cert, tmp_path_factory):
    from baku.serve.process import ServerProcess
    from baku.serve.random_checkpoint import random_checkpoint

    ck = random_checkpoint(tmp_path_factory.mktemp("tls-ck"), cameras=["front"], image_size=32, proprio_dim=4,
                           action_dim=3)
    with ServerProcess(ck, "--token", TOKEN, "--tls-cert", str(cert[0]), "--tls-key", str(cert[1]),
                       "--no-new-instructions") as srv:
        yield srv


def _obs() -> dict:
    rng = np.random.default_rng(0)
    return {"images": {"front": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)},
            "proprio": np.zeros(4, np.float32), "instruction": "reach the red cube"}


def test_wss_round_trip_with_a_ca_file_or_a_context(tls_server, cert, monkeypatch):
    assert tls_server.url.startswith("wss://localhost:")
    with PolicyClient(tls_server.url, token=TOKEN, timeout=20, ca_file=str(cert[0])) as c:
        assert c.infer(_obs())["action"].shape == (3,)
    ctx = ssl.create_default_context(cafile=str(cert[0]))
    with PolicyClient(tls_server.url.replace("localhost", "127.0.0.1"), token=TOKEN, timeout=20,
                      ssl_context=ctx) as c:  # the certificate names the IP address too
        assert c.ping() >= 0
    monkeypatch.setenv("BAKU_SERVE_CA", str(cert[0]))  # what `baku record --url wss://...` relies on
    assert PolicyClient(tls_server.url, token=TOKEN, timeout=20).ping() >= 0
    with pytest.raises(PolicyError) as e:  # TLS does not replace the token
        PolicyClient(tls_server.url, token="wrong", timeout=20, ca_file=str(cert[0]))
    assert e.value.code in ("unauthorized", "rate_limited")


def test_unverified_or_plain_clients_are_refused(tls_server):
    with pytest.raises(PolicyUnavailable, match="(?i)certificate"):  # system CAs do not know this certificate
        PolicyClient(tls_server.url, token=TOKEN, timeout=20)
    with pytest.raises(PolicyUnavailable):  # plain websocket to a TLS port
        PolicyClient(f"ws://127.0.0.1:{tls_server.port}", token=TOKEN, timeout=20, connect_timeout=10)
    assert tls_server.alive()


def test_cli_refuses_half_a_tls_configuration(tmp_path, cert):
    import argparse

    from baku.cli import UserError
    from baku.commands.serve import _tls

    with pytest.raises(UserError, match="both"):
        _tls(argparse.Namespace(tls_cert=str(cert[0]), tls_key=None))
    with pytest.raises(UserError, match="tls-cert"):
        _tls(argparse.Namespace(tls_cert=str(tmp_path / "missing.pem"), tls_key=str(cert[1])))
    assert isinstance(_tls(argparse.Namespace(tls_cert=str(cert[0]), tls_key=str(cert[1]))), ssl.SSLContext)
