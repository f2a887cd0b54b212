"""TLS of the gRPC port: server certificate, optionally verified client certificates (mTLS)."""

from __future__ import annotations

from pathlib import Path

import grpc

from fapc.server.config import TlsConfig


def _read(path: str, field: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"tls.{field}: cannot read {path!r}: {e.strerror}") from None
    if b"-----BEGIN" not in data:
        raise ValueError(f"tls.{field}: {path!r} is not PEM")
    return data


def server_credentials(config: TlsConfig) -> grpc.ServerCredentials | None:
    """The port's credentials; ``None`` = plaintext (no certificate configured).

    With ``client_ca_file`` every client must present a certificate signed by that CA
    (a client without one cannot connect).
    """
    if not config.enabled:
        return None
    key = _read(config.key_file, "key_file")
    chain = _read(config.cert_file, "cert_file")
    ca = _read(config.client_ca_file, "client_ca_file") if config.client_ca_file else None
    return grpc.ssl_server_credentials(
        [(key, chain)], root_certificates=ca, require_client_auth=ca is not None)


def add_port(server: grpc.aio.Server, address: str, config: TlsConfig) -> int:
    """Listen on ``address`` with TLS when configured; the bound port (0 = failed)."""
    credentials = server_credentials(config)
    if credentials is None:
        return server.add_insecure_port(address)
    return server.add_secure_port(address, credentials)
