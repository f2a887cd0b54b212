"""What one replica does when it finds it lost a session to another (docs/sessions.md).

Every snapshot write and delete carries the ownership epoch the replica claimed when it
created or resumed the session (:mod:`fapc.server.resume`). When the store refuses one
(another replica resumed the session since), or a ResumeSession, GetSession, GetMap,
ListSessions or StreamFrames, or the periodic check of attached streams
(``snapshots.fence_check_s``), finds the store's epoch moved on, :class:`Fence` drops
the session here:
the call, and its attached stream, end with ``FAILED_PRECONDITION`` ("session <id> is
now served by another replica (epoch N > M)"), its memory is released, and later calls
for the id get ``NOT_FOUND`` ("session <id> was moved to another replica (epoch N > M)"),
as for any closed session.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence

from fapc.server.backlog import Backlog, Fail
from fapc.server.errors import SessionFenced
from fapc.server.metrics import Metrics
from fapc.server.resume import Snapshotter, stale_many
from fapc.server.sessions import Session, SessionManager


class Fence:
    """Runs one servicer's snapshot writes; a fenced one drops the session from it.

    ``backlogs`` is the servicer's (session id -> its attached stream's backlog) and
    ``manager`` returns its :class:`SessionManager` (set once the model is loaded).
    """

    def __init__(self, snapshots: Snapshotter | None, backlogs: dict[str, Backlog],
                 manager: Callable[[], SessionManager], metrics: Metrics):
        self.snapshots = snapshots
        self.backlogs = backlogs
        self.manager = manager
        self.metrics = metrics

    async def snapshot(self, session: Session, why: str) -> None:
        """Take a snapshot of ``session`` under its lock (periodic, drain);
        :class:`SessionFenced` when this replica lost it (then dropped)."""
        if self.snapshots is not None:
            async with session.lock:
                await self._dropping(self.snapshots.take(session, why), session)

    async def final(self, session: Session, client_close: bool) -> bool:
        """Closing (the caller holds the lock): the client's close deletes the snapshot
        (unless ``keep_on_close``); idle expiry keeps a final one, so the session can
        still be resumed. False when that final snapshot could not be written: the
        caller keeps the session open. :class:`SessionFenced` when this replica lost it
        (dropped)."""
        if self.snapshots is None:
            return True
        if client_close and not self.snapshots.config.keep_on_close:
            await self._dropping(self.snapshots.forget(session), session)
            return True
        if client_close:  # kept: with nothing new it writes nothing a fence could refuse
            fenced = (await stale_many(self.snapshots, [session], "close"))[0]
            if fenced is not None:
                self.drop(session, fenced)
                raise fenced
        write = self.snapshots.take(session, "close" if client_close else "idle")
        return bool(await self._dropping(write, session))

    async def check(self, session: Session, why: str) -> None:
        """A call for a session open here (``why``: resume, read, stream; one store read):
        drop it and raise :class:`SessionFenced` when another replica claimed it since, so
        no caller is answered from a stale copy (ResumeSession then restores the store's)."""
        fenced = (await self._drop_stale([session], why))[0]
        if fenced is not None:
            raise fenced

    async def check_many(self, sessions: Sequence[Session], why: str,
                         background: bool = False) -> list[bool]:
        """:meth:`check` of many sessions with one store read (ListSessions, attached
        streams): whether each is still this replica's; the others are dropped, their
        streams ended."""
        return [e is None for e in await self._drop_stale(sessions, why, background)]

    async def _drop_stale(self, sessions: Sequence[Session], why: str,
                          background: bool = False) -> list[SessionFenced | None]:
        fenced = await stale_many(self.snapshots, sessions, why, background)
        for session, error in zip(sessions, fenced, strict=True):
            if error is not None:
                async with session.lock:  # after the frame in progress
                    self.drop(session, error)
        return fenced

    async def _dropping(self, write: Awaitable[object], session: Session) -> object:
        try:
            return await write
        except SessionFenced as e:
            self.drop(session, e)
            raise

    def drop(self, session: Session, error: SessionFenced) -> None:
        """End the session's stream here with ``error`` and forget the session (idempotent;
        call under the session's lock)."""
        backlog = self.backlogs.get(session.id)
        if backlog is not None and session.stream is not None:
            backlog.interrupt(Fail(error.code, error.message))
        if session.segmenter is not None:
            self.manager().close(session, error.reason)
            self.metrics.sessions_closed.labels("moved").inc()
