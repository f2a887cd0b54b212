"""Session snapshots: one checksummed blob per session, and the stores that keep them.

Blob layout (every integer little-endian; docs/sessions.md)::

    b"FAPCSNAP" | sha256(rest) (32 bytes) | rest
    rest = uint32 header length | UTF-8 JSON header | OnlineSegmenter.state_bytes()

A store also keeps each session's ownership epoch; ``put``/``delete`` under an older
epoch than the stored one are refused (:class:`SnapshotFenced`; docs/sessions.md, Fencing).
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import struct
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from fapc.server.errors import (
    SnapshotCorrupt,
    SnapshotFenced,
    SnapshotIncompatible,
    SnapshotStoreError,
)
from fapc.wire import MAX_FRAME_INDEX

log = logging.getLogger(__name__)

MAGIC = b"FAPCSNAP"
VERSION = 1
_DIGEST = 32
_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")  # session ids are hex or URL-safe base64
_TMP_NAME = re.compile(r"\.[A-Za-z0-9_-]{1,128}\.[0-9a-f]{32}\.tmp")  # LocalDirStore._stage
STALE_TMP_S = 3600.0  # a temporary file untouched this long is a dead writer's, not staging
HEAD_BYTES = 64 * 1024  # a blob's first bytes hold its header (whose config is under 1 KiB)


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
    epoch: int = 0  # the ownership epoch of the replica that wrote it; 0: before fencing
    model_digest: str = ""  # weights_digest() of the writer's model; "": before digests


_HEADER_FIELDS = ("session_id", "principal", "created_unix", "frames_processed",
                  "frames_dropped", "frames_rejected", "frames_skipped", "last_index",
                  "taken_unix")


def encode_snapshot(snap: SessionSnapshot) -> bytes:
    """The blob of ``snap`` (layout in the module docstring)."""
    header = {name: getattr(snap, name) for name in _HEADER_FIELDS}
    header["version"] = VERSION
    header["epoch"] = snap.epoch  # an extra key: readers before fencing ignore it
    header["model_digest"] = snap.model_digest  # likewise for readers before digests
    header["config"] = base64.b64encode(snap.config).decode()
    blob = json.dumps(header, sort_keys=True).encode()
    rest = struct.pack("<I", len(blob)) + blob + snap.state
    return MAGIC + hashlib.sha256(rest).digest() + rest


def decode_snapshot(data: bytes, where: str) -> SessionSnapshot:
    """The snapshot in ``data``; :class:`SnapshotCorrupt` naming ``where`` when it is bad,
    :class:`SnapshotIncompatible` when it is intact but of another format version."""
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
        if not isinstance(header, dict):
            raise TypeError(f"a JSON {type(header).__name__}, not an object")
        version = header.get("version")
        if version != VERSION:
            owner = header.get("principal")
            raise SnapshotIncompatible(
                f"{where}: written in snapshot format version {version!r}; this server "
                f"reads version {VERSION} only (a server of the writer's release resumes it)",
                principal=owner if isinstance(owner, str) else None)
        fields = {name: header[name] for name in _HEADER_FIELDS}
        fields["epoch"] = int(header.get("epoch", 0))  # absent: written before fencing
        fields["model_digest"] = str(header.get("model_digest", ""))  # absent: before digests
        _check_numbers(fields)
        config = base64.b64decode(header["config"], validate=True)
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        if isinstance(e, SnapshotIncompatible):
            raise
        raise SnapshotCorrupt(f"{where}: snapshot header is unreadable: {e}") from None
    return SessionSnapshot(config=config, state=rest[4 + size:], **fields)


def _check_numbers(fields: dict) -> None:
    """``ValueError`` unless the counters and the last index fit a session's (a release
    that took frame indices over 2^31 - 1 wrote them into snapshots)."""
    for name in ("frames_processed", "frames_dropped", "frames_rejected", "frames_skipped"):
        if type(fields[name]) is not int or not 0 <= fields[name] < 2**64:
            raise ValueError(f"{name} {fields[name]!r} is not a frame count")
    last = fields["last_index"]
    if type(last) is not int or not -1 <= last <= MAX_FRAME_INDEX:
        raise ValueError(f"last_index {last!r} is not a frame index (-1 to {MAX_FRAME_INDEX})")


def header_owner(head: bytes) -> str | None:
    """The owner principal a blob's first bytes name, unverified (the checksum needs the
    whole blob): enough to answer another principal without reading the rest. ``None``
    when they hold no readable header."""
    start = len(MAGIC) + _DIGEST
    try:
        (size,) = struct.unpack("<I", head[start:start + 4])
        owner = json.loads(head[start + 4:start + 4 + size]).get("principal")
    except (struct.error, ValueError, AttributeError):
        return None
    return owner if isinstance(owner, str) else None


@dataclass(frozen=True)
class StoreSetup:
    """What a store's own configuration means for the sessions in it (read at start)."""

    problems: tuple[str, ...] = ()  # ways it can lose records, one line each
    max_blob_bytes: int | None = None  # the largest snapshot it takes; None: no bound known
    max_blob_setting: str = ""  # the store's setting that sets it, for messages


class SnapshotStore(Protocol):
    """Where snapshots live: bytes by session id (the blob is checked by the reader), and
    each session's ownership epoch (see the module docstring)."""

    def claim(self, session_id: str) -> int: ...  # the next epoch, atomically (first: 1)

    # epoch 1 for an id the store has no record or snapshot of, atomically; False
    # (nothing written) when it has one: a session live or resumable on some replica
    def claim_unused(self, session_id: str) -> bool: ...

    def current(self, session_id: str) -> int: ...  # the stored epoch; 0: never claimed

    # current() of each id in one request; None where the stored record is not an epoch
    # (SnapshotStoreError only when the store cannot be read at all)
    def currents(self, session_ids: Sequence[str]) -> list[int | None]: ...

    def put(self, session_id: str, data: bytes, epoch: int) -> None: ...  # or SnapshotFenced

    # None: no snapshot; ``size`` >= 0: its first ``size`` bytes only
    def get(self, session_id: str, size: int = -1) -> bytes | None: ...

    def delete(self, session_id: str, epoch: int) -> None: ...  # snapshot and epoch; fenced

    def describe(self) -> str: ...

    def ping(self) -> None: ...  # SnapshotStoreError unless the store can be written

    def setup(self) -> StoreSetup: ...  # what its configuration means for the sessions


def check_id(session_id: str) -> str:
    """``session_id`` when it is safe as a file name / key part; ``ValueError`` otherwise."""
    if not _SAFE_ID.fullmatch(session_id):
        raise ValueError(f"session_id: {session_id!r} is not a valid session id")
    return session_id


class LocalDirStore:
    """One folder; per session ``<id>.snap`` (the blob), ``<id>.owner`` (its epoch) and
    ``<id>.lock`` (``flock``-ed by claims, writes and deletes). Files are written through
    a temporary file, fsync and rename (docs/sessions.md)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise self._fail("create it", e) from None
        self._remove_stale_tmp()

    def _remove_stale_tmp(self) -> None:
        """Delete the temporary files of writers killed before their rename; only old ones
        (another replica sharing the folder may be staging one now)."""
        cutoff = time.time() - STALE_TMP_S
        try:
            entries = list(os.scandir(self.path))
        except OSError:
            return  # ping() reports a folder that cannot be used
        for entry in entries:
            if not _TMP_NAME.fullmatch(entry.name):
                continue
            with contextlib.suppress(OSError):  # gone meanwhile, or not ours to remove
                if entry.stat(follow_symlinks=False).st_mtime < cutoff:
                    os.unlink(entry.path)
                    log.info("stale snapshot temporary file removed",
                             extra={"file": entry.path})

    def setup(self) -> StoreSetup:
        return StoreSetup()  # nothing to report: fsynced files of any size

    def ping(self) -> None:
        """Raise :class:`SnapshotStoreError` unless a file can be written, made durable and
        removed in the folder (a read-only or full volume fails at start)."""
        try:
            probe = self._stage("probe", b"fapc store probe\n")
            self._sync_dir()
            probe.unlink()
        except OSError as e:
            raise self._fail("write in it", e) from None

    def file(self, session_id: str) -> Path:
        return self.path / f"{check_id(session_id)}.snap"

    def owner_file(self, session_id: str) -> Path:
        return self.path / f"{check_id(session_id)}.owner"

    def _fail(self, what: str, e: OSError) -> SnapshotStoreError:
        return SnapshotStoreError(f"snapshot store {self.path}: cannot {what}: {e}")

    @contextlib.contextmanager
    def _io(self, what: str) -> Iterator[None]:
        """An ``OSError`` inside (not already the store's) becomes: cannot ``what``."""
        try:
            yield
        except SnapshotStoreError:
            raise
        except OSError as e:
            raise self._fail(what, e) from None

    def _gone(self) -> SnapshotStoreError:
        return SnapshotStoreError(f"snapshot store {self.path}: the folder is gone")

    def describe(self) -> str:
        return f"dir:{self.path}"

    @contextlib.contextmanager
    def _locked(self, session_id: str) -> Iterator[None]:
        """Hold the session's lock file (``flock``); a waiter that got the lock of a file
        ``delete`` unlinked meanwhile retries."""
        path = self.path / f"{check_id(session_id)}.lock"
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                try:
                    same = os.stat(path).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    yield
                    return
            finally:
                os.close(fd)  # releases the lock

    def _stage(self, session_id: str, data: bytes) -> Path:
        """A temporary file in the folder holding ``data``, flushed to disk."""
        tmp = self.path / f".{session_id}.{uuid.uuid4().hex}.tmp"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        except OSError:
            tmp.unlink(missing_ok=True)
            raise
        return tmp

    def _sync_dir(self) -> None:
        """Make a rename itself durable (POSIX: fsync the directory)."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _epoch(self, session_id: str) -> int:
        """The stored epoch (0 without an owner file); a damaged one is a store error."""
        path = self.owner_file(session_id)
        try:
            record = json.loads(path.read_text())
            if record.get("owner_record") != 1 or not isinstance(record.get("epoch"), int):
                raise ValueError(f"unexpected fields {sorted(record)}")
            return record["epoch"]
        except FileNotFoundError:
            if not self.path.is_dir():  # an unmounted volume is not "never claimed"
                raise self._gone() from None
            return 0
        except (ValueError, AttributeError) as e:
            raise SnapshotStoreError(f"snapshot store {self.path}: {path.name} is not an "
                                     f"ownership record: {e}") from None
        except OSError as e:
            raise self._fail(f"read {path.name}", e) from None

    def _check_epoch(self, session_id: str, epoch: int) -> None:
        """:class:`SnapshotFenced` unless ``epoch`` is the stored one (the lock held)."""
        current = self._epoch(session_id)
        if current != epoch:
            raise SnapshotFenced(self.describe(), session_id, epoch, current)

    def claim(self, session_id: str) -> int:
        return self._claim(session_id, unused_only=False)

    def claim_unused(self, session_id: str) -> bool:
        return self._claim(session_id, unused_only=True) != 0

    def _claim(self, session_id: str, unused_only: bool) -> int:
        """Write the next epoch and return it; 0 (nothing written) when ``unused_only`` and
        the id has a record."""
        with self._io(f"claim {session_id}"), self._locked(session_id):
            current = self._epoch(session_id)
            # a snapshot without a record (written before fencing) is resumable too
            if unused_only and (current != 0 or self.file(session_id).exists()):
                return 0
            record = json.dumps({"owner_record": 1, "epoch": current + 1}).encode()
            os.replace(self._stage(session_id, record), self.owner_file(session_id))
            self._sync_dir()
            return current + 1

    def current(self, session_id: str) -> int:
        return self._epoch(session_id)

    def currents(self, session_ids: Sequence[str]) -> list[int | None]:
        if not self.path.is_dir():  # not per session: that would read as damaged records
            raise self._gone()
        epochs: list[int | None] = []
        for session_id in session_ids:
            try:
                epochs.append(self._epoch(session_id))
            except SnapshotStoreError:  # a damaged record: that session alone is unknown
                epochs.append(None)
        return epochs

    def put(self, session_id: str, data: bytes, epoch: int) -> None:
        final = self.file(session_id)
        tmp = None
        try:
            with self._io(f"write {final.name}"):
                tmp = self._stage(session_id, data)
                with self._locked(session_id):
                    self._check_epoch(session_id, epoch)
                    os.replace(tmp, final)
                self._sync_dir()
        finally:
            if tmp is not None:
                tmp.unlink(missing_ok=True)  # gone after the rename; left when refused

    def get(self, session_id: str, size: int = -1) -> bytes | None:
        try:
            with open(self.file(session_id), "rb") as f:
                return f.read(size)
        except FileNotFoundError:
            return None
        except OSError as e:
            raise self._fail(f"read {session_id}", e) from None

    def delete(self, session_id: str, epoch: int) -> None:
        with self._io(f"delete {session_id}"), self._locked(session_id):
            self._check_epoch(session_id, epoch)
            self.file(session_id).unlink(missing_ok=True)
            self.owner_file(session_id).unlink(missing_ok=True)
            (self.path / f"{session_id}.lock").unlink(missing_ok=True)
            self._sync_dir()  # else a power loss can bring a closed session back
