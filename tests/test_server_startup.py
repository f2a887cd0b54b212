"""Start-up failures: one line on stderr naming the setting, exit 1, nothing left running.

``fapc-server`` runs as a real process against held ports and bad files (principals, TLS
made with tests/_pki.py); ``create_server`` runs in-process where what matters is that a
failed start leaves no port listening.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from _pki import CA
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from fapc.server import MetricsConfig, ServerConfig, WorkersConfig, create_server
from fapc.server.config import AuthConfig, SnapshotConfig, TlsConfig
from fapc.server.errors import StartupError
from fapc.server.tls import check_dates

NOW = datetime.datetime.now(datetime.UTC).replace(microsecond=0)
DAY = datetime.timedelta(days=1)

BASE = ["--host", "127.0.0.1", "--port", "0", "--weights", "untrained", "--workers", "1",
        "--torch-threads", "1", "--metrics-port", "-1", "--log-format", "text"]


def fapc_server(*args: str, env: dict[str, str] | None = None, **run: Any
                ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fapc.server", *BASE, *args],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}, **run)


def last_line(proc: subprocess.CompletedProcess, rc: int) -> str:
    """The one line a failed start ends with, after checking nothing else went wrong."""
    err = proc.stderr
    assert proc.returncode == rc, err
    for noise in ("Traceback", "Event loop is closed", "was never awaited"):
        assert noise not in err, err
    line = err.splitlines()[-1]
    assert line.startswith("fapc-server: "), err
    return line


@contextlib.contextmanager
def held_port() -> Iterator[int]:
    """A port of 127.0.0.1 that a plain socket listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@pytest.fixture(scope="module")
def pem(tmp_path_factory) -> dict[str, Path]:
    """A CA, a server certificate and key, and the key of another certificate."""
    ca = CA("fapc startup test CA")
    folder = tmp_path_factory.mktemp("pki")
    server, other = ca.issue("localhost", server=True), ca.issue("localhost", server=True)
    files = {"ca": ca.pem, "cert": server.cert, "key": server.key, "other_key": other.key}
    for name, data in files.items():
        (folder / f"{name}.pem").write_bytes(data)
    return {name: folder / f"{name}.pem" for name in files}


def dated(not_before: datetime.datetime, not_after: datetime.datetime, *, key=None,
          cn: str = "localhost", serial: int = 7, long_name: bool = False
          ) -> tuple[x509.Certificate, bytes]:
    """A self-signed certificate with these dates, and its PEM key (``long_name``: a
    subject and issuer of over 255 bytes, so their DER lengths take two bytes)."""
    key = key or ec.generate_private_key(ec.SECP256R1())
    attrs = [x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    if long_name:
        attrs += [x509.NameAttribute(oid, "n" * 60) for oid in (
            NameOID.ORGANIZATION_NAME, NameOID.ORGANIZATIONAL_UNIT_NAME, NameOID.LOCALITY_NAME,
            NameOID.STATE_OR_PROVINCE_NAME, NameOID.STREET_ADDRESS)]
    name = x509.Name(attrs)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(serial)
            .not_valid_before(not_before).not_valid_after(not_after)
            .sign(key, hashes.SHA256()))
    pem_key = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    return cert, pem_key


def pem_of(*certs: x509.Certificate) -> bytes:
    return b"".join(c.public_bytes(serialization.Encoding.PEM) for c in certs)


def write_pair(folder: Path, name: str, cert_pem: bytes, key_pem: bytes) -> tuple[Path, Path]:
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    cert.write_bytes(cert_pem)
    key.write_bytes(key_pem)
    return cert, key


def tls_args(cert: Path, key: Path) -> list[str]:
    return ["--set", f"tls.cert_file={cert}", "--set", f"tls.key_file={key}"]


def config(**kw) -> ServerConfig:
    kw.setdefault("metrics", MetricsConfig(port=-1))
    kw.setdefault("port", 0)
    return ServerConfig(host="127.0.0.1", grace_s=0.5,
                        workers=WorkersConfig(workers=1, torch_threads=1), **kw)


# ---------------------------------------------------------------- fapc-server processes

def test_ports_in_use_name_the_setting():
    with held_port() as port:
        line = last_line(fapc_server("--set", "metrics.host=127.0.0.1",
                                     "--metrics-port", str(port)), 1)
        assert line == (f"fapc-server: cannot start: metrics.port: cannot listen on "
                        f"127.0.0.1:{port}: [Errno 98] Address already in use")
        line = last_line(fapc_server("--port", str(port)), 1)
        assert line.startswith(f"fapc-server: cannot start: port: cannot listen on "
                               f"127.0.0.1:{port}: the port is in use")


def _without_low_ports() -> None:
    """In the child before exec: root loses the capability to bind ports below 1024."""
    import ctypes

    pr_capbset_drop, cap_net_bind_service = 24, 10
    if ctypes.CDLL(None, use_errno=True).prctl(pr_capbset_drop, cap_net_bind_service,
                                               0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP, CAP_NET_BIND_SERVICE)")


def test_a_port_without_the_privilege_says_so():
    """It was reported as "the port is in use, or the host is not an address of this
    machine"; the reason is that ports below 1024 need privileges."""
    low = int(Path("/proc/sys/net/ipv4/ip_unprivileged_port_start").read_text())
    if os.geteuid() != 0 and low <= 1023:
        pytest.skip("this machine lets anyone bind ports below 1024")
    preexec = _without_low_ports if os.geteuid() == 0 else None
    line = last_line(fapc_server("--port", "1023", preexec_fn=preexec), 1)
    assert line == ("fapc-server: cannot start: port: cannot listen on 127.0.0.1:1023: "
                    "permission denied: ports below 1024 need privileges")


def test_help_is_plain_text_and_loads_no_torch():
    """--help showed the docstring's reST ("``fapc-server``") and imported torch and the
    server first (about 4 s)."""
    code = ("import sys\nfrom fapc.server.__main__ import main\ntry:\n    main(['--help'])\n"
            "except SystemExit as e:\n    print('exit', e.code, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.startswith("usage: fapc-server") and "``" not in out
    assert "--port PORT" in out and "fapc-server --config server.yaml" in out  # examples
    assert out.splitlines()[-1] == "exit 0 False"


def test_bad_tls_files_name_the_setting_not_the_weights(pem, tmp_path):
    line = last_line(fapc_server(*tls_args(pem["cert"], pem["other_key"])), 1)
    assert f"tls.key_file: '{pem['other_key']}' is not the key of the certificate" in line
    line = last_line(fapc_server(*tls_args(pem["key"], pem["key"])), 1)
    assert f"tls.cert_file: '{pem['key']}' holds no certificate" in line
    line = last_line(fapc_server(*tls_args(pem["cert"], tmp_path / "missing.key")), 1)
    assert "tls.key_file: cannot read" in line and "missing.key" in line
    assert "--weights" not in line


def test_an_expired_certificate_is_refused_with_its_dates(tmp_path):
    cert, key = dated(NOW - 30 * DAY, NOW - DAY)
    cert_file, key_file = write_pair(tmp_path, "expired", pem_of(cert), key)
    line = last_line(fapc_server(*tls_args(cert_file, key_file)), 1)
    assert line.startswith(f"fapc-server: cannot start: tls.cert_file: '{cert_file}': the "
                           f"certificate expired on {NOW - DAY:%Y-%m-%d %H:%M:%S} UTC (valid "
                           f"from {NOW - 30 * DAY:%Y-%m-%d %H:%M:%S}; now ")


def test_bad_principals_files_name_the_setting_and_the_line(tmp_path):
    missing = tmp_path / "missing.yaml"
    line = last_line(fapc_server("--set", f"auth.principals_file={missing}"), 1)
    assert line == (f"fapc-server: cannot start: auth.principals_file '{missing}': "
                    "cannot read: No such file or directory")
    broken = tmp_path / "principals.yaml"
    broken.write_text("principals:\n  alice: {token_sha256: [abc\n")
    line = last_line(fapc_server("--set", f"auth.principals_file={broken}"), 1)
    assert line.startswith(f"fapc-server: cannot start: auth.principals_file '{broken}': "
                           "not valid YAML: line 3, column 1: expected ',' or ']'")


def test_bad_settings_from_the_environment_exit_2():
    line = last_line(fapc_server(env={"FAPC_LOG_LEVEL": "verbose"}), 2)
    assert line == ("fapc-server: log_level must be one of DEBUG, INFO, WARNING, ERROR, "
                    "CRITICAL, got 'verbose'")


# ---------------------------------------------------------------- create_server in-process

async def test_a_failed_start_leaves_no_port_listening(model):
    grpc_port = free_port()
    with held_port() as metrics_port:
        cfg = config(port=grpc_port, metrics=MetricsConfig(host="127.0.0.1", port=metrics_port))
        with pytest.raises(StartupError, match=rf"^metrics\.port: cannot listen on "
                                               rf"127\.0\.0\.1:{metrics_port}: "):
            await create_server(cfg, model=model)
    assert port_is_free(grpc_port)  # the gRPC port was bound before the metrics port failed


async def test_tls_files_are_checked_before_anything_listens(model, pem, tmp_path):
    def tls(cert: Path, key: Path, ca: Path | None = None) -> ServerConfig:
        return config(tls=TlsConfig(cert_file=str(cert), key_file=str(key),
                                    client_ca_file=str(ca or "")))

    cases = [
        (tls(pem["cert"], pem["other_key"]), r"tls\.key_file: .* is not the key of"),
        (tls(pem["key"], pem["key"]), r"tls\.cert_file: .* holds no certificate .*"
                                      r"it holds a private key: is it tls\.key_file\?"),
        (tls(pem["cert"], pem["cert"]), r"tls\.key_file: .* holds no private key .*"
                                        r"is it tls\.cert_file\?"),
        (tls(pem["cert"], pem["key"], ca=pem["key"]), r"tls\.client_ca_file: .* holds no "
                                                      "certificate"),
    ]
    garbled = tmp_path / "garbled.pem"
    garbled.write_text("-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydA==\n"
                       "-----END CERTIFICATE-----\n")
    cases.append((tls(garbled, pem["key"]), r"tls\.cert_file: .* a certificate does not parse"))
    encrypted = tmp_path / "encrypted.pem"
    encrypted.write_text("-----BEGIN ENCRYPTED PRIVATE KEY-----\nAAAA\n"
                         "-----END ENCRYPTED PRIVATE KEY-----\n")
    cases.append((tls(pem["cert"], encrypted), r"tls\.key_file: .* is encrypted"))
    for cfg, match in cases:
        with pytest.raises(StartupError, match=match):
            await create_server(cfg, model=model)
    server, _ = await create_server(tls(pem["cert"], pem["key"], ca=pem["ca"]), model=model)
    await server.stop(0)


async def test_a_snapshot_folder_that_cannot_be_made_names_snapshots_path(model, tmp_path):
    (tmp_path / "a_file").write_text("")
    threads = torch.get_num_threads()
    cfg = config(snapshots=SnapshotConfig(store="dir", path=str(tmp_path / "a_file" / "snaps")))
    with pytest.raises(StartupError, match=r"^snapshots\.path: .*a_file/snaps"):
        await create_server(cfg, model=model)
    assert torch.get_num_threads() == threads  # as before the attempt (embedded use)


async def test_principals_errors_name_the_file_setting(model, tmp_path):
    path = tmp_path / "principals.yaml"
    path.write_text("principals:\n  alice: {max_fps: -1}\n")
    cfg = config(auth=AuthConfig(principals_file=str(path)))
    with pytest.raises(StartupError, match=rf"^auth\.principals_file '{path}': principals"
                                           r"\.alice\.max_fps must be a finite number >= 0"):
        await create_server(cfg, model=model)


# ---------------------------------------------------------------- certificate dates

def test_an_expired_certificate_anywhere_in_the_chain_is_refused(caplog):
    leaf, _ = dated(NOW - DAY, NOW + DAY)
    old, _ = dated(NOW - 9 * DAY, NOW - 2 * DAY, cn="intermediate")
    check_dates(pem_of(leaf), "ok.pem")
    with pytest.raises(ValueError, match=r"tls\.cert_file: 'chain\.pem': certificate 2 of the "
                                         r"chain expired on "):
        check_dates(pem_of(leaf, old), "chain.pem")
    with pytest.raises(ValueError, match="the certificate expired"):  # once "now" is past
        check_dates(pem_of(leaf), "ok.pem", now=NOW + 2 * DAY)


async def test_a_not_yet_valid_certificate_starts_with_a_warning(model, tmp_path, caplog):
    """Clock skew (a certificate issued a minute ago on a host whose clock runs ahead)
    heals by itself: refusing it would turn it into a crash loop under a supervisor."""
    cert, key = dated(NOW + DAY, NOW + 30 * DAY)
    cert_file, key_file = write_pair(tmp_path, "future", pem_of(cert), key)
    with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
        server, _ = await create_server(
            config(tls=TlsConfig(cert_file=str(cert_file), key_file=str(key_file))), model=model)
        await server.stop(0)
    warning, = (r.getMessage() for r in caplog.records if r.name == "fapc.server.tls")
    assert f"the certificate is not valid before {NOW + DAY:%Y-%m-%d %H:%M:%S} UTC" in warning


# ---------------------------------------------------------------- warm-up

_FIRST_FRAMES = """
import asyncio, logging, sys
import grpc
from numba.core.registry import CPUDispatcher
from fapc.client import frame_request, session_config
from fapc.data.synthetic import SyntheticScan
from fapc.server import MetricsConfig, ServerConfig, create_server
from fapc.server.config import ModelSettings
from fapc.v1 import service_pb2 as pb, service_pb2_grpc as pb_grpc

def compiled():
    return {f"{m}.{n}": len(d.signatures) for m, mod in list(sys.modules.items())
            if m.startswith("fapc") for n, d in vars(mod).items() if isinstance(d, CPUDispatcher)}

async def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    config = ServerConfig(host="127.0.0.1", port=0, metrics=MetricsConfig(port=-1),
                          model=ModelSettings(weights="untrained"))
    server, port = await create_server(config)
    before = compiled()
    scan = SyntheticScan(1, num_frames=4, width=96, height=72)
    async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        sid = (await stub.CreateSession(session_config(scan.intrinsics, label_image=True))
               ).session_id
        async for r in stub.StreamFrames(iter([frame_request(f, session_id=sid) for f in scan])):
            assert r.status == pb.FRAME_STATUS_PROCESSED, r
        [c async for c in stub.GetMap(pb.GetMapRequest(session_id=sid))]
    await server.stop(0)
    new = {k: v for k, v in compiled().items() if v != before.get(k, 0)}
    print("compiled by the frames:", new)

asyncio.run(main())
"""


def test_the_server_is_serving_only_once_its_first_frames_need_no_compiling():
    """Health said SERVING while the numba kernels still had to compile: the first frame
    took 10-25x the others. Start-up warms up first (a fresh process, so that no other
    test compiled them), saying so in the log."""
    out = subprocess.run([sys.executable, "-c", _FIRST_FRAMES], capture_output=True,
                         text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert "compiled by the frames: {}" in out.stdout, out.stdout
    log = out.stderr.splitlines()
    warming = next(i for i, line in enumerate(log) if line.startswith("warming up"))
    assert log[warming + 1:].index("warm-up done") < log[warming + 1:].index("server ready")
