"""Every error type of the server: what answers a call or a frame, what stops a start, and
what a snapshot store raises."""

from __future__ import annotations

import grpc


class ServiceError(Exception):
    """A call or frame answered with a gRPC status (``code``) and a message."""

    def __init__(self, code: grpc.StatusCode, message: str,
                 trailers: tuple[tuple[str, str], ...] = ()):
        self.code = code
        self.message = message
        self.trailers = trailers  # trailing metadata of the ended call (x-fapc-resume)
        super().__init__(f"{code.name}: {message}")


class SessionFenced(ServiceError):
    """FAILED_PRECONDITION: this replica's claim on the session is stale — the store's
    ownership epoch is ``current``, not this replica's ``epoch`` (docs/sessions.md,
    Fencing). ``reason`` is what later calls for the id are told it "was"."""

    def __init__(self, session_id: str, epoch: int, current: int):
        self.epoch, self.current = epoch, current
        if current > epoch:
            self.reason = f"moved to another replica (epoch {current} > {epoch})"
            message = f"session {session_id} is now served by another replica " \
                      f"(epoch {current} > {epoch})"
        else:  # the record is gone (closed or expired elsewhere) or was reset
            self.reason = f"closed or expired by another replica (epoch {current}, " \
                          f"this replica's {epoch})"
            message = f"session {session_id} is no longer owned by this replica: it was " \
                      f"{self.reason}"
        super().__init__(grpc.StatusCode.FAILED_PRECONDITION, message)


class StartupError(OSError):
    """The server did not start, and nothing of it is left listening or running.

    The message names the setting (or the file it names) to fix, e.g.
    ``metrics.port: cannot listen on 0.0.0.0:9464: [Errno 98] Address already in use``.
    An ``OSError``: what failed is outside the settings' values (a file, a port, the store,
    the device), and callers that caught the store's ``OSError`` still catch it.
    """


class SnapshotRefused(ValueError):
    """A stored snapshot this server will not resume. ``principal``: the owner its header
    names, where the checksum vouches for the header (None: it cannot be told); a caller
    answers anyone else as if there were no snapshot."""

    def __init__(self, message: str, principal: str | None = None):
        super().__init__(message)
        self.principal = principal


class SnapshotCorrupt(SnapshotRefused):
    """A snapshot that cannot be trusted: bad magic, checksum mismatch, unreadable header,
    or an intact one filed under another session's id."""


class SnapshotIncompatible(SnapshotRefused):
    """An intact snapshot this server cannot continue: another format version
    (``FAILED_PRECONDITION``, not ``DATA_LOSS``: a server of the writer's release
    resumes it)."""


class SnapshotStoreError(OSError):
    """The store could not be read or written (I/O error, Redis unreachable)."""


class SnapshotFenced(SnapshotStoreError):
    """A write refused: the session was claimed by a later owner since the writer's claim.

    ``current`` is the stored epoch (0: the session's record is gone: closed or expired).
    """

    def __init__(self, store: str, session_id: str, epoch: int, current: int):
        self.session_id, self.epoch, self.current = session_id, epoch, current
        super().__init__(f"snapshot store {store}: session {session_id} is owned by epoch "
                         f"{current}, not by this writer's epoch {epoch}: not written")
