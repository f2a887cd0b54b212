"""Session snapshots: one checksummed blob per session, and the stores that keep them.

A snapshot holds a session's whole state: the segmenter's (map, trees, feature memory,
frame counter, settings: ``OnlineSegmenter.state_bytes``), the effective
``SessionConfig``, the owner principal and the session's counters, among them the last
frame index it includes (what a resuming client re-sends after).

Blob layout (every integer little-endian)::

    b"FAPCSNAP" | sha256(rest) (32 bytes) | rest
    rest = uint32 header length | UTF-8 JSON header | segmenter state bytes

:func:`decode_snapshot` verifies the checksum first, so a torn or altered blob is a
:class:`SnapshotCorrupt` naming the session, never a half-restored session. Stores only
move bytes: :class:`LocalDirStore` (a folder, one file per session, written atomically)
and :class:`RedisStore` (one key per session, shared by every replica that reaches it).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import struct
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

MAGIC = b"FAPCSNAP"
VERSION = 1
_DIGEST = 32
_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")  # session ids are hex or URL-safe base64


class SnapshotCorrupt(ValueError):
    """A snapshot that cannot be trusted: bad magic, checksum mismatch, unreadable header."""


class SnapshotStoreError(OSError):
    """The store could not be read or written (I/O error, Redis unreachable)."""


@dataclass(frozen=True)
class SessionSnapshot:
    """One session's whole state, as written to and read from a store."""

    session_id: str
    principal: str  # owner ("" when authentication is off)
    config: bytes  # the effective fapc.v1.SessionConfig, serialised
    created_unix: float
    frames_processed: int
    frames_dropped: int
    frames_rejected: int
    frames_skipped: int
    last_index: int  # last frame index the state includes; -1 before the first
    taken_unix: float  # when the snapshot was taken
    state: bytes  # OnlineSegmenter.state_bytes()


_HEADER_FIELDS = ("session_id", "principal", "created_unix", "frames_processed",
                  "frames_dropped", "frames_rejected", "frames_skipped", "last_index",
                  "taken_unix")


def encode_snapshot(snap: SessionSnapshot) -> bytes:
    """The blob of ``snap`` (layout in the module docstring)."""
    header = {name: getattr(snap, name) for name in _HEADER_FIELDS}
    header["version"] = VERSION
    header["config"] = base64.b64encode(snap.config).decode()
    blob = json.dumps(header, sort_keys=True).encode()
    rest = struct.pack("<I", len(blob)) + blob + snap.state
    return MAGIC + hashlib.sha256(rest).digest() + rest


def decode_snapshot(data: bytes, where: str) -> SessionSnapshot:
    """The snapshot in ``data``; :class:`SnapshotCorrupt` naming ``where`` when it is bad."""
    data = bytes(data)
    if len(data) < len(MAGIC) + _DIGEST + 4 or not data.startswith(MAGIC):
        raise SnapshotCorrupt(f"{where}: not a FAPC session snapshot (bad magic or truncated, "
                              f"{len(data)} bytes)")
    digest, rest = data[len(MAGIC):len(MAGIC) + _DIGEST], data[len(MAGIC) + _DIGEST:]
    if hashlib.sha256(rest).digest() != digest:
        raise SnapshotCorrupt(f"{where}: checksum mismatch (sha256 of {len(rest)} bytes "
                              f"differs from the stored one): the snapshot is corrupt")
    (size,) = struct.unpack("<I", rest[:4])
    try:
        header = json.loads(rest[4:4 + size].decode())
        if header.get("version") != VERSION:
            raise SnapshotCorrupt(f"{where}: snapshot version {header.get('version')!r} is "
                                  f"not {VERSION}")
        fields = {name: header[name] for name in _HEADER_FIELDS}
        config = base64.b64decode(header["config"], validate=True)
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, ValueError) as e:
        if isinstance(e, SnapshotCorrupt):
            raise
        raise SnapshotCorrupt(f"{where}: snapshot header is unreadable: {e}") from None
    return SessionSnapshot(config=config, state=rest[4 + size:], **fields)


class SnapshotStore(Protocol):
    """Where snapshots live: bytes by session id (the blob is checked by the reader)."""

    def put(self, session_id: str, data: bytes) -> None: ...

    def get(self, session_id: str) -> bytes | None: ...  # None: no snapshot

    def delete(self, session_id: str) -> None: ...

    def describe(self) -> str: ...


def check_id(session_id: str) -> str:
    """``session_id`` when it is safe as a file name / key part; ``ValueError`` otherwise."""
    if not _SAFE_ID.fullmatch(session_id):
        raise ValueError(f"session_id: {session_id!r} is not a valid session id")
    return session_id


class LocalDirStore:
    """One file per session in ``path``, written through a temporary file, fsync and rename.

    A reader sees either the previous snapshot or the new one, never a partial file; a
    crash mid-write leaves at most a ``.tmp`` file, which is never read.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    def file(self, session_id: str) -> Path:
        return self.path / f"{check_id(session_id)}.snap"

    def put(self, session_id: str, data: bytes) -> None:
        final = self.file(session_id)
        tmp = self.path / f".{session_id}.{uuid.uuid4().hex}.tmp"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
            self._sync_dir()
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise SnapshotStoreError(f"snapshot store {self.path}: cannot write {final.name}: "
                                     f"{e}") from None

    def _sync_dir(self) -> None:
        """Make the rename itself durable (POSIX: fsync the directory)."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def get(self, session_id: str) -> bytes | None:
        try:
            return self.file(session_id).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as e:
            raise SnapshotStoreError(f"snapshot store {self.path}: cannot read "
                                     f"{session_id}: {e}") from None

    def delete(self, session_id: str) -> None:
        self.file(session_id).unlink(missing_ok=True)

    def describe(self) -> str:
        return f"dir:{self.path}"


class RedisStore:
    """One Redis key per session (``prefix + id``), optionally expiring after ``ttl_s``."""

    def __init__(self, url: str, *, prefix: str = "fapc:snapshot:", ttl_s: float = 0.0,
                 timeout_s: float = 5.0):
        import redis  # only servers that use Redis need the client installed

        self._errors = (redis.RedisError, OSError)
        self.url = url
        self.prefix = prefix
        self.ttl_s = ttl_s
        self._redis = redis.Redis.from_url(url, socket_timeout=timeout_s,
                                           socket_connect_timeout=timeout_s)

    def key(self, session_id: str) -> str:
        return self.prefix + check_id(session_id)

    def _fail(self, what: str, e: Exception) -> SnapshotStoreError:
        return SnapshotStoreError(f"snapshot store {self.describe()}: cannot {what}: {e}")

    def put(self, session_id: str, data: bytes) -> None:
        ttl = int(self.ttl_s * 1000) or None
        try:
            self._redis.set(self.key(session_id), data, px=ttl)  # one SET: atomic
        except self._errors as e:
            raise self._fail(f"write {session_id}", e) from None

    def get(self, session_id: str) -> bytes | None:
        try:
            return self._redis.get(self.key(session_id))
        except self._errors as e:
            raise self._fail(f"read {session_id}", e) from None

    def delete(self, session_id: str) -> None:
        try:
            self._redis.delete(self.key(session_id))
        except self._errors as e:
            raise self._fail(f"delete {session_id}", e) from None

    def ping(self) -> None:
        """Raise :class:`SnapshotStoreError` unless the server answers."""
        try:
            self._redis.ping()
        except self._errors as e:
            raise self._fail("reach the server", e) from None

    def describe(self) -> str:
        return f"redis:{self.url}"
