"""TLS of the gRPC port: the server certificate, optionally verified client certificates.

The files are checked with ``cryptography`` at start and at each reload (a mistake is a
``ValueError`` naming the setting) and re-read when they change (:class:`ReloadingCredentials`);
docs/security.md says what is checked and how a renewal is served.
"""

from __future__ import annotations

import datetime
import errno
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import grpc
from cryptography import x509
from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519, rsa

from fapc.server.config import TlsConfig

log = logging.getLogger(__name__)

CERT_MARK = b"-----BEGIN CERTIFICATE-----"
KEY_MARK = b"PRIVATE KEY-----"  # BEGIN PRIVATE KEY, BEGIN EC/RSA PRIVATE KEY, ...
_KEY_BLOCK = re.compile(rb"-----BEGIN ([A-Z ]*)PRIVATE KEY-----.+?-----END \1PRIVATE KEY-----",
                        re.S)
# what BoringSSL serves: RSA, ECDSA on these curves, Ed25519 (not Ed448, DSA, brainpool...)
GRPC_CURVES = ("secp256r1", "secp384r1", "secp521r1")
EXPIRY_WARNING = datetime.timedelta(days=14)  # a certificate this close to notAfter is logged
# why a file cannot be read that is the file's (fixed by changing it, which a poll sees);
# any other (no file descriptor left, no memory, an I/O error) is this host's, for a while
_FILE_ERRNOS = frozenset({errno.ENOENT, errno.EACCES, errno.EPERM, errno.EISDIR,
                          errno.ENOTDIR, errno.ELOOP, errno.ENAMETOOLONG})


def _read(path: str, field: str) -> bytes:
    """The file's bytes; ``ValueError`` when the file is the reason, ``OSError`` when this
    host is (the process has no file descriptor left: a reload tries again)."""
    try:
        return Path(path).read_bytes()
    except OSError as e:
        error = ValueError if e.errno in _FILE_ERRNOS else OSError
        raise error(f"tls.{field}: cannot read {path!r}: {e.strerror}") from None


def _certificates(pem: bytes, field: str, path: str) -> list[x509.Certificate]:
    """The certificates of ``pem``; ``ValueError`` naming ``tls.<field>`` when it has none
    or one does not parse."""
    if CERT_MARK not in pem:
        hint = " (it holds a private key: is it tls.key_file?)" if KEY_MARK in pem else ""
        raise ValueError(f"tls.{field}: {path!r} holds no certificate "
                         f"({CERT_MARK.decode()}){hint}")
    try:
        return x509.load_pem_x509_certificates(pem)
    except ValueError as e:
        raise ValueError(f"tls.{field}: {path!r}: a certificate does not parse ({e})") from None


def check_dates(pem: bytes, path: str, now: datetime.datetime | None = None) -> None:
    """Refuse (``ValueError`` naming ``tls.cert_file``) a chain with an expired
    certificate; log a warning for one not yet valid (clock skew heals by itself)."""
    now = now or datetime.datetime.now(datetime.UTC)
    for i, cert in enumerate(_certificates(pem, "cert_file", path)):
        which = "the certificate" if i == 0 else f"certificate {i + 1} of the chain"
        start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
        if end < now:
            raise ValueError(f"tls.cert_file: {path!r}: {which} expired on {_date(end)} "
                             f"(valid from {start:%Y-%m-%d %H:%M:%S}; now {_date(now)}); "
                             "every handshake would fail")
        if start > now:
            log.warning("tls.cert_file: %r: %s is not valid before %s (now %s): clients "
                        "refuse it until then, or this host's clock is behind",
                        path, which, _date(start), _date(now))


def _kind(key: object) -> str:
    """A public key's type as gRPC's TLS library tells them apart."""
    if isinstance(key, ec.EllipticCurvePublicKey):
        return f"EC {key.curve.name}"
    if isinstance(key, rsa.RSAPublicKey):
        return "RSA"
    return "Ed25519" if isinstance(key, ed25519.Ed25519PublicKey) else type(key).__name__


def _private_key(key: bytes, path: str) -> object:
    """The first private key of ``key`` (the one OpenSSL and gRPC use)."""
    if KEY_MARK not in key:
        hint = " (it holds a certificate: is it tls.cert_file?)" if CERT_MARK in key else ""
        raise ValueError(f"tls.key_file: {path!r} holds no private key "
                         f"(-----BEGIN ... {KEY_MARK.decode()}){hint}")
    if b"ENCRYPTED" in key:
        raise ValueError(f"tls.key_file: {path!r} is encrypted; gRPC needs the key "
                         "unencrypted (openssl pkey -in KEY -out KEY.plain)")
    block = _KEY_BLOCK.search(key)
    try:
        return serialization.load_pem_private_key(block.group(0) if block else key, None)
    except (ValueError, TypeError, UnsupportedAlgorithm) as e:
        raise ValueError(f"tls.key_file: {path!r}: not a private key OpenSSL can use "
                         f"({e})") from None


def check_files(config: TlsConfig, key: bytes, chain: bytes, ca: bytes | None) -> None:
    """``ValueError`` naming the setting unless the files' contents ``key``, ``chain`` and
    ``ca`` make a working TLS port."""
    check_dates(chain, config.cert_file)
    served = _certificates(chain, "cert_file", config.cert_file)[0].public_key()
    own = _private_key(key, config.key_file).public_key()
    der = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if own.public_bytes(*der) != served.public_bytes(*der):
        keys = len(_KEY_BLOCK.findall(key))
        raise ValueError(
            f"tls.key_file: {config.key_file!r} is not the key of the certificate in "
            f"tls.cert_file {config.cert_file!r}"
            + (f" (it holds {keys} private keys; the first is used)" if keys > 1 else ""))
    if _kind(served) not in ("RSA", "Ed25519", *(f"EC {c}" for c in GRPC_CURVES)):
        what = "tls.cert_file, tls.key_file" + (", tls.client_ca_file" if ca else "")
        raise ValueError(f"{what}: gRPC cannot serve {config.cert_file!r} with "
                         f"{config.key_file!r} ({_kind(served)}): its TLS library "
                         "(BoringSSL) takes RSA, ECDSA P-256/P-384/P-521 and Ed25519 keys "
                         "and certificates, not Ed448, DSA, brainpool or secp256k1")
    if ca is not None:
        _certificates(ca, "client_ca_file", config.client_ca_file)


class _Material(NamedTuple):
    """The checked contents of the TLS files."""

    key: bytes
    chain: bytes
    ca: bytes | None
    not_after: datetime.datetime  # the chain's earliest notAfter (an intermediate's too)
    ca_not_after: datetime.datetime | None  # the client CA bundle's earliest; None: none


def load_files(config: TlsConfig) -> _Material:
    """Read and check the files (:func:`check_files`); ``ValueError`` naming the setting
    (``OSError`` naming it when this host, not the file, could not read it)."""
    key = _read(config.key_file, "key_file")
    chain = _read(config.cert_file, "cert_file")
    ca = _read(config.client_ca_file, "client_ca_file") if config.client_ca_file else None
    check_files(config, key, chain, ca)
    return _Material(key, chain, ca, _not_after(chain), _not_after(ca) if ca else None)


def _not_after(pem: bytes) -> datetime.datetime:
    """The earliest notAfter of a checked PEM bundle: handshakes fail from then on."""
    return min(c.not_valid_after_utc for c in x509.load_pem_x509_certificates(pem))


def _signature(paths: tuple[str, ...]) -> tuple[tuple[int, int, int, int] | None, ...]:
    """What changes when a file is replaced: a rename or a k8s secret's symlink swap (the
    inode), a rewrite in place (time and size), a chmod or chown that makes a refused file
    readable (the inode's change time). None: the file is not there."""
    out = []
    for path in paths:
        try:
            st = os.stat(path)
            out.append((st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size))
        except OSError:
            out.append(None)
    return tuple(out)


class ReloadingCredentials:
    """The port's TLS credentials, re-read when the files change (docs/security.md).

    :meth:`poll` (the server calls it every ``check_every_s``) reads and checks the
    files when their :func:`_signature` changed; a set that passes is handed to gRPC by
    :meth:`fetch` for the next connections, one that fails is refused with a warning and
    the previous certificate stays. ``on_result("loaded" | "refused")`` counts reloads.
    """

    def __init__(self, config: TlsConfig, *, check_every_s: float = 10.0,
                 on_result: Callable[[str], None] | None = None):
        self.config = config
        self.check_every_s = check_every_s
        self._paths = tuple(p for p in (config.key_file, config.cert_file,
                                        config.client_ca_file) if p)
        self.on_result = on_result or (lambda result: None)
        self._polling = threading.Lock()  # one poll at a time; it reads the files
        self._handover = threading.Lock()  # guards _pending; held for no file reading
        self._served = _signature(self._paths)  # before reading: a change meanwhile shows
        self._material = load_files(config)
        self._refused: tuple | None = None
        self._retry = False  # _refused was this host's failure (OSError): try it again
        self._pending: grpc.ServerCertificateConfiguration | None = None  # for gRPC
        self._warned_at: float | None = None
        self._ca_warned_at: float | None = None
        self._warn_if_expiring()

    @property
    def not_after(self) -> datetime.datetime:
        """When the served chain expires (its earliest notAfter)."""
        return self._material.not_after

    @property
    def client_ca_not_after(self) -> datetime.datetime | None:
        """When the client CA bundle's first CA expires (None: no bundle)."""
        return self._material.ca_not_after

    def credentials(self) -> grpc.ServerCredentials:
        """Served from :meth:`fetch` (with ``check_every_s`` 0 nothing polls: the files as
        read at start)."""
        return grpc.dynamic_ssl_server_credentials(
            _configuration(self._material), self.fetch,
            require_client_authentication=self._material.ca is not None)

    def fetch(self) -> grpc.ServerCertificateConfiguration | None:
        """The set :meth:`poll` loaded since gRPC last asked, else None (no change). gRPC
        calls it before every handshake, holding its port's lock: it reads no file, never
        raises."""
        with self._handover:
            pending, self._pending = self._pending, None
        return pending

    def poll(self) -> None:
        """Look at the files now; never raises (a failure is logged, the served set stays)."""
        try:
            with self._polling:
                self._reload_if_changed()
        except Exception:  # logged; the served certificate stays
            log.exception("tls: checking the certificate files failed; the served "
                          "certificate stays")

    def _reload_if_changed(self) -> None:
        signature = _signature(self._paths)
        if signature == self._served or (signature == self._refused and not self._retry):
            self._warn_if_expiring()
            return
        try:
            material = load_files(self.config)
        except (ValueError, OSError) as e:  # OSError: no file descriptor, nowhere to stage
            self._refuse(signature, e)
            return
        if material[:3] == self._material[:3]:  # touched, chmod'ed, put back: no news
            self._served, self._refused = signature, None
            return
        old = self._material
        self._served, self._refused, self._material = signature, None, material
        with self._handover:
            self._pending = _configuration(material)
        if material.ca != old.ca:
            self._ca_warned_at = None  # a new bundle: its own expiry warning
            log.info("tls: verifying client certificates with the new client CA bundle %r "
                     "from the next connection on", self.config.client_ca_file)
        if material.chain != old.chain or material.ca == old.ca:
            self._warned_at = None  # a new certificate: its own expiry warning
            log.info("tls: serving the new certificate of %r from the next connection on "
                     "(valid until %s)", self.config.cert_file, _date(material.not_after))
        self._warn_if_expiring()
        self.on_result("loaded")

    def _refuse(self, signature: tuple, error: ValueError | OSError) -> None:
        """Keep the served set; warn and count once per change of the files. A failure
        of this host, not of the files, is tried again at each poll until it passes (or
        the files are found wrong: that is warned of too, not counted again)."""
        again = signature == self._refused  # tried again: the last failure was this host's
        self._refused, self._retry = signature, isinstance(error, OSError)
        if again and self._retry:
            log.debug("tls: the changed files are still refused: %s", error)
            self._warn_if_expiring()
            return
        log.warning("tls: the changed files are refused, the previous certificate stays "
                    "(valid until %s): %s", _date(self.not_after), error)
        if not again:
            self.on_result("refused")

    def _warn_if_expiring(self) -> None:
        """A warning when the served certificate, or a CA of the client CA bundle, is
        within EXPIRY_WARNING of expiring; again a day later while nothing replaces it."""
        if _due(self.not_after, self._warned_at):
            self._warned_at = time.monotonic()
            log.warning("tls.cert_file: %r expires on %s (in %.1f days); replace the files: "
                        "the server re-reads them", self.config.cert_file,
                        _date(self.not_after), _days_left(self.not_after))
        if _due(self.client_ca_not_after, self._ca_warned_at):
            self._ca_warned_at = time.monotonic()
            log.warning("tls.client_ca_file: %r holds a CA that expires on %s (in %.1f "
                        "days): clients whose certificates it signed are refused from then "
                        "on; add its successor to the bundle: the server re-reads it",
                        self.config.client_ca_file, _date(self.client_ca_not_after),
                        _days_left(self.client_ca_not_after))


def _due(not_after: datetime.datetime | None, warned_at: float | None) -> bool:
    """Whether ``not_after`` is close enough to warn of, and not warned of today."""
    return (not_after is not None and _days_left(not_after) < EXPIRY_WARNING.days
            and (warned_at is None or time.monotonic() - warned_at >= 86400))


def _configuration(m: _Material) -> grpc.ServerCertificateConfiguration:
    return grpc.ssl_server_certificate_configuration([(m.key, m.chain)], root_certificates=m.ca)


def _days_left(when: datetime.datetime) -> float:
    return max((when - datetime.datetime.now(datetime.UTC)).total_seconds(), 0.0) / 86400


def _date(when: datetime.datetime) -> str:
    return f"{when:%Y-%m-%d %H:%M:%S} UTC"


def server_credentials(config: TlsConfig) -> ReloadingCredentials | None:
    """The port's credentials, re-read when the files change; ``None`` = plaintext.
    ``ValueError`` naming the setting when a file cannot be read or used."""
    if not config.enabled:
        return None
    return ReloadingCredentials(config, check_every_s=config.reload_check_s)
def add_port(server: grpc.aio.Server, address: str,
             credentials: grpc.ServerCredentials | None) -> int:
    """Listen on ``address`` (TLS with ``credentials``, else plaintext); the bound port.
    ``OSError`` with the reason a plain socket gets when gRPC cannot bind it (gRPC only
    logs why)."""
    try:
        if credentials is None:
            port = server.add_insecure_port(address)
        else:
            port = server.add_secure_port(address, credentials)
    except RuntimeError:  # "Failed to bind to address ..." (gRPC logged why on stderr)
        port = 0
    if port == 0:
        raise OSError(f"cannot listen on {address}: {_bind_error(address)}")
    return port


def _bind_error(address: str) -> str:
    """Why a plain TCP socket cannot bind ``address`` ("HOST:PORT", "[::]:PORT")."""
    host, _, port = address.rpartition(":")
    try:
        family, kind, proto, _, where = socket.getaddrinfo(
            host.strip("[]") or None, int(port), type=socket.SOCK_STREAM,
            flags=socket.AI_PASSIVE)[0]
        with socket.socket(family, kind, proto) as probe:
            probe.bind(where)
    except OSError as e:  # gaierror too: a host name that does not resolve
        if e.errno == errno.EACCES and int(port) < 1024:
            return "permission denied: ports below 1024 need privileges"
        reasons = {errno.EADDRINUSE: "the port is in use",
                   errno.EADDRNOTAVAIL: "the host is not an address of this machine"}
        return reasons.get(e.errno, e.strerror or str(e))
    return "the port is in use, or the host is not an address of this machine"  # freed since
