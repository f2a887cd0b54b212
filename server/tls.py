"""TLS of the gRPC port: server certificate, optionally verified client certificates (mTLS).

The files are checked when the server starts, with the standard library's ``ssl``
(OpenSSL): the chain parses, the key parses and is the key of the chain's first
certificate, the client CA bundle holds certificates; then with gRPC itself, whose
BoringSSL takes fewer key types. A mistake is a ``ValueError`` naming the setting, not a
port that fails to bind or fails every handshake.

The port re-reads the files when they change (:class:`ReloadingCredentials`, polled by the
server): a renewed certificate is served from the next connection on, without a restart. A
replacement that fails the same checks is refused with a warning and the previous
certificate stays.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import errno
import logging
import os
import re
import socket
import ssl
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import grpc

from fapc.server._x509 import chain_not_after, check_dates
from fapc.server.config import TlsConfig

log = logging.getLogger(__name__)

CERT_MARK = b"-----BEGIN CERTIFICATE-----"
KEY_MARK = b"PRIVATE KEY-----"  # BEGIN PRIVATE KEY, BEGIN EC/RSA PRIVATE KEY, ...
_KEY_BEGIN = re.compile(rb"-----BEGIN [A-Z ]*PRIVATE KEY-----")
# OpenSSL's reasons for a key that is not the certificate's, and what to add: another key
# of its type, or a key of another type (OpenSSL puts it in the slot of its type, which
# holds no certificate)
_NOT_ITS_KEY = {"KEY_VALUES_MISMATCH": "",
                "NO_CERTIFICATE_ASSIGNED": " (nor of its type, e.g. an EC key beside an RSA "
                                           "certificate)"}
EXPIRY_WARNING = datetime.timedelta(days=14)  # a certificate this close to notAfter is logged
# why a file cannot be read that is the file's (fixed by changing it, which a poll sees);
# any other (no file descriptor left, no memory, an I/O error) is this host's, for a while
_FILE_ERRNOS = frozenset({errno.ENOENT, errno.EACCES, errno.EPERM, errno.EISDIR,
                          errno.ENOTDIR, errno.ELOOP, errno.ENAMETOOLONG})


def _read(path: str, field: str) -> bytes:
    """The file's bytes; ``ValueError`` when the file is the reason, ``OSError`` when this
    host is (the process has no file descriptor left: a reload tries again)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        error = ValueError if e.errno in _FILE_ERRNOS else OSError
        raise error(f"tls.{field}: cannot read {path!r}: {e.strerror}") from None
    if b"-----BEGIN" not in data:
        raise ValueError(f"tls.{field}: {path!r} is not PEM")
    return data


def _no_password() -> bytes:
    return b""  # never prompt on the terminal: an encrypted key is refused before this


def _check_certificates(pem: bytes, field: str, path: str) -> None:
    """``ValueError`` unless ``pem`` holds certificates that OpenSSL parses."""
    if CERT_MARK not in pem:
        hint = " (it holds a private key: is it tls.key_file?)" if KEY_MARK in pem else ""
        raise ValueError(f"tls.{field}: {path!r} holds no certificate "
                         f"({CERT_MARK.decode()}){hint}")
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_verify_locations(
            cadata=pem.decode("latin-1"))
    except (ssl.SSLError, ValueError) as e:
        raise ValueError(f"tls.{field}: {path!r}: a certificate does not parse ({e})") from None


@contextlib.contextmanager
def _file_of(data: bytes) -> Iterator[str]:
    """A path OpenSSL can open that holds ``data``: a file in memory on Linux (a private key
    never reaches a disk), else one in a private temporary folder; removed after."""
    fd = None
    if hasattr(os, "memfd_create") and os.path.isdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # a sandbox may forbid it: the folder then
            fd = os.memfd_create("fapc-tls")
    if fd is not None:
        try:
            with open(fd, "wb", closefd=False) as f:
                f.write(data)
            yield f"/proc/self/fd/{fd}"
        finally:
            os.close(fd)
        return
    with tempfile.TemporaryDirectory(prefix="fapc-tls-") as folder:  # mode 0700
        path = os.path.join(folder, "pem")
        with open(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as f:
            f.write(data)
        yield path


def check_files(config: TlsConfig, key: bytes, chain: bytes, ca: bytes | None) -> None:
    """``ValueError`` naming the setting unless the files' contents ``key``, ``chain`` and
    ``ca`` make a working TLS port."""
    _check_certificates(chain, "cert_file", config.cert_file)
    check_dates(chain, config.cert_file)
    if KEY_MARK not in key:
        hint = " (it holds a certificate: is it tls.cert_file?)" if CERT_MARK in key else ""
        raise ValueError(f"tls.key_file: {config.key_file!r} holds no private key "
                         f"(-----BEGIN ... {KEY_MARK.decode()}){hint}")
    if b"ENCRYPTED" in key:
        raise ValueError(f"tls.key_file: {config.key_file!r} is encrypted; gRPC needs the key "
                         "unencrypted (openssl pkey -in KEY -out KEY.plain)")
    try:  # the bytes gRPC is given, not the files again: they may have changed since
        with _file_of(chain) as chain_path, _file_of(key) as key_path:
            ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(
                chain_path, key_path, password=_no_password)
    except ssl.SSLError as e:
        if e.reason in _NOT_ITS_KEY:
            keys = len(_KEY_BEGIN.findall(key))
            first = f" (it holds {keys} private keys; the first is used)" if keys > 1 else ""
            raise ValueError(f"tls.key_file: {config.key_file!r} is not the key of the "
                             f"certificate in tls.cert_file {config.cert_file!r}"
                             f"{_NOT_ITS_KEY[e.reason]}{first}") from None
        raise ValueError(f"tls.key_file: {config.key_file!r}: not a private key OpenSSL "
                         f"can use ({e})") from None
    if ca is not None:
        _check_certificates(ca, "client_ca_file", config.client_ca_file)
    _check_grpc_serves(config, key, chain, ca)


def _check_grpc_serves(config: TlsConfig, key: bytes, chain: bytes, ca: bytes | None) -> None:
    """``ValueError`` unless gRPC itself makes a TLS port of the set. Its TLS library
    (BoringSSL) takes fewer key types and curves than the OpenSSL of the checks above
    (not Ed448, DSA, brainpool or secp256k1): such a set made a port that 'cannot listen'
    at start, and at a reload gRPC kept the old certificate while this one was reported
    served. Checked on a port nobody can reach (an abstract unix socket on Linux: no file,
    no folder, nothing to write; else a free loopback port), started and stopped at once:
    a port that is only bound keeps its socket open after ``stop``."""
    credentials = grpc.ssl_server_credentials([(key, chain)], root_certificates=ca,
                                              require_client_auth=ca is not None)
    address = (f"unix-abstract:fapc-tls-check-{uuid.uuid4().hex}"
               if sys.platform.startswith("linux") else "127.0.0.1:0")
    with ThreadPoolExecutor(max_workers=1) as pool:
        server = grpc.server(pool)
        try:
            bound = server.add_secure_port(address, credentials)
        except RuntimeError:  # "Failed to bind": gRPC logged why on stderr
            bound = 0
        if bound:
            server.start()
        server.stop(None).wait()
    if not bound:
        what = "tls.cert_file, tls.key_file" + (", tls.client_ca_file" if ca else "")
        raise ValueError(f"{what}: gRPC cannot serve {config.cert_file!r} with "
                         f"{config.key_file!r}: its TLS library (BoringSSL) takes RSA, "
                         "ECDSA P-256/P-384/P-521 and Ed25519 keys and certificates, "
                         "not Ed448, DSA, brainpool or secp256k1")


class _Material(NamedTuple):
    """The checked contents of the TLS files."""

    key: bytes
    chain: bytes
    ca: bytes | None
    not_after: datetime.datetime | None  # the chain's earliest (chain_not_after); None: unread
    ca_not_after: datetime.datetime | None  # the client CA bundle's earliest; None: none


def load_files(config: TlsConfig) -> _Material:
    """Read and check the files (:func:`check_files`); ``ValueError`` naming the setting
    (``OSError`` naming it when this host, not the file, could not read it)."""
    key = _read(config.key_file, "key_file")
    chain = _read(config.cert_file, "cert_file")
    ca = _read(config.client_ca_file, "client_ca_file") if config.client_ca_file else None
    check_files(config, key, chain, ca)
    return _Material(key, chain, ca, chain_not_after(chain),
                     chain_not_after(ca) if ca is not None else None)


def _signature(paths: tuple[str, ...]) -> tuple[tuple[int, int, int, int] | None, ...]:
    """What changes when a file is replaced: a rename or a k8s secret's symlink swap (the
    inode), a rewrite in place (time and size), a chmod or chown that makes a refused file
    readable (the inode's change time). None: the file is not there."""
    out = []
    for path in paths:
        try:
            st = os.stat(path)
        except OSError:
            out.append(None)
            continue
        out.append((st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size))
    return tuple(out)


class ReloadingCredentials:
    """The port's TLS credentials, re-read when the files change.

    :meth:`watch_forever` (the server runs it) calls :meth:`poll` every ``check_every_s``
    in a thread: it compares the files' inode, time and size with those of the files it
    serves; when they differ it reads and checks them like at start. A set that passes is
    kept for gRPC, which asks :meth:`fetch` before each new connection's handshake and
    serves it from that connection on (connections already open keep theirs). One that
    fails (a key and certificate written one after the other and caught in between, an
    expired certificate) is refused with a warning and the previous certificate stays,
    until the files change again (or, when this host failed the check, not the files,
    until a poll's check passes). Whether clients must present a certificate is fixed at
    start: the client CA bundle can be replaced, not added or removed.

    ``on_result("loaded" | "refused")`` is told of each reload (the metrics' counter).
    """

    def __init__(self, config: TlsConfig, *, check_every_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic,
                 on_result: Callable[[str], None] | None = None):
        self.config = config
        self.check_every_s = check_every_s
        self._paths = tuple(p for p in (config.key_file, config.cert_file,
                                        config.client_ca_file) if p)
        self._clock = clock
        self.on_result = on_result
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
    def not_after(self) -> datetime.datetime | None:
        """When the served chain expires: its certificate's or an intermediate's notAfter,
        the earlier (None: its dates could not be read)."""
        return self._material.not_after

    @property
    def client_ca_not_after(self) -> datetime.datetime | None:
        """When the first CA of the client CA bundle expires: clients whose certificates
        it signed are refused from then on (None: no bundle, or no date read)."""
        return self._material.ca_not_after

    def credentials(self) -> grpc.ServerCredentials:
        m = self._material
        if self.check_every_s == 0:  # tls.reload_check_s 0: the files as read at start
            return grpc.ssl_server_credentials(
                [(m.key, m.chain)], root_certificates=m.ca, require_client_auth=m.ca is not None)
        return grpc.dynamic_ssl_server_credentials(
            _configuration(m), self.fetch, require_client_authentication=m.ca is not None)

    def fetch(self) -> grpc.ServerCertificateConfiguration | None:
        """The set :meth:`poll` loaded since gRPC last asked, else None (no change).

        gRPC calls it before every handshake, on its own threads, holding the GIL and the
        port's lock: it reads no file and never raises."""
        with self._handover:
            pending, self._pending = self._pending, None
        return pending

    async def watch_forever(self) -> None:
        """:meth:`poll` every ``check_every_s``, off the event loop, until cancelled: a
        renewal is checked, counted and warned of whether or not clients connect."""
        while True:
            await asyncio.sleep(self.check_every_s)
            await asyncio.to_thread(self.poll)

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
        self._tell("loaded")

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
            self._tell("refused")

    def _warn_if_expiring(self) -> None:
        """A warning when the served certificate, or a CA of the client CA bundle, is
        within EXPIRY_WARNING of expiring; again a day later while nothing replaces it."""
        if self._due(self.not_after, self._warned_at):
            self._warned_at = self._clock()
            log.warning("tls.cert_file: %r expires on %s (in %.1f days); replace the files: "
                        "the server re-reads them", self.config.cert_file,
                        _date(self.not_after), _days_left(self.not_after))
        if self._due(self.client_ca_not_after, self._ca_warned_at):
            self._ca_warned_at = self._clock()
            log.warning("tls.client_ca_file: %r holds a CA that expires on %s (in %.1f "
                        "days): clients whose certificates it signed are refused from then "
                        "on; add its successor to the bundle: the server re-reads it",
                        self.config.client_ca_file, _date(self.client_ca_not_after),
                        _days_left(self.client_ca_not_after))

    def _due(self, not_after: datetime.datetime | None, warned_at: float | None) -> bool:
        """Whether ``not_after`` is close enough to warn of, and not warned of today."""
        if not_after is None:
            return False
        left = not_after - datetime.datetime.now(datetime.UTC)
        return left < EXPIRY_WARNING and (warned_at is None or
                                          self._clock() - warned_at >= 86400)

    def _tell(self, result: str) -> None:
        if self.on_result is not None:
            self.on_result(result)


def _configuration(m: _Material) -> grpc.ServerCertificateConfiguration:
    return grpc.ssl_server_certificate_configuration([(m.key, m.chain)], root_certificates=m.ca)


def _days_left(when: datetime.datetime | None) -> float:
    if when is None:
        return 0.0
    left = when - datetime.datetime.now(datetime.UTC)
    return max(left.total_seconds(), 0.0) / 86400


def _date(when: datetime.datetime | None) -> str:
    return "an unread date" if when is None else f"{when:%Y-%m-%d %H:%M:%S} UTC"


def server_credentials(config: TlsConfig) -> ReloadingCredentials | None:
    """The port's credentials, re-read when the files change; ``None`` = plaintext (no
    certificate configured).

    With ``client_ca_file`` every client must present a certificate signed by that CA
    (a client without one cannot connect). ``ValueError`` naming the setting when a file
    cannot be read or used (:func:`check_files`).
    """
    if not config.enabled:
        return None
    return ReloadingCredentials(config, check_every_s=config.reload_check_s)


def add_port(server: grpc.aio.Server, address: str,
             credentials: grpc.ServerCredentials | None) -> int:
    """Listen on ``address`` (TLS with ``credentials``, else plaintext); the bound port.

    ``OSError`` when gRPC cannot bind it, with the reason a plain socket gets (gRPC only
    logs it): in use, no privilege for a port below 1024, not an address of this host.
    """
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
