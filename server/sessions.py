"""The open sessions of one server: their ids, their owners, the room the limits leave.

A :class:`~fapc.server.session.Session` is created or resumed here and opened with the
server's :class:`~fapc.server.session.Runtime`; its actor calls :meth:`SessionManager.forget`
when it closes. Everything else about a session is its own.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import secrets
from collections import Counter, OrderedDict
from collections.abc import Iterator

import grpc

from fapc.model import FAPCNet, weights_digest
from fapc.pipeline import OnlineSegmenter
from fapc.server.config import ServerConfig, physical_memory_bytes
from fapc.server.errors import ServiceError
from fapc.server.session import Runtime, Session
from fapc.server.session_config import effective_config, segmenter_config
from fapc.v1 import service_pb2 as pb

log = logging.getLogger(__name__)

GONE_REMEMBERED = 1024  # closed session ids kept to tell "closed" from "unknown"
PROPOSED_ID = re.compile(r"[0-9a-f]{32}")  # a client-proposed id: 128 random bits, hex
SHOWN_ID_CHARS = 64  # ids are 32 hex digits; a longer one is shown cut to this


def shown_id(session_id: str) -> str:
    """``repr(session_id)`` for messages and logs, cut when it is longer than any id can be:
    an error must not echo megabytes of a client's string back (or into every log line)."""
    if len(session_id) <= SHOWN_ID_CHARS:
        return repr(session_id)
    return f"{session_id[:SHOWN_ID_CHARS]!r}... ({len(session_id)} characters)"


class SessionManager:
    """The open sessions of one server: create, look up, adopt, forget, expire."""

    def __init__(self, config: ServerConfig, model: FAPCNet, model_name: str,
                 runtime: Runtime, point_row_bytes: int):
        self.config = config
        self.model = model
        self.model_name = model_name
        self.model_digest = weights_digest(model)  # in snapshots: same name, other weights
        self.runtime = runtime
        runtime.forget = self.forget
        self.point_row_bytes = point_row_bytes  # one map point's arrays, at the least
        self._open: dict[str, Session] = {}
        self._resuming: Counter[str] = Counter()  # principal -> resumes in flight (room held)
        self._points_resuming = 0  # map points held for resumes in flight (max_points_total)
        self._gone: OrderedDict[str, str] = OrderedDict()  # id -> why it is gone
        self._gone_owner: dict[str, str] = {}  # id -> its principal, for ids in _gone

    def __len__(self) -> int:
        return len(self._open)

    def warn_of_outgrowing(self, max_blob_bytes: int | None, setting: str) -> None:
        """Start-up warnings, at ``point_row_bytes`` a point: the limits let the maps outgrow
        this machine's memory, or a session the largest snapshot the store takes
        (``max_blob_bytes``, its ``setting``; None: no bound)."""
        lim, row = self.config.limits, self.point_row_bytes
        points = lim.max_points_total or lim.max_sessions * lim.max_points_per_session
        need, have = points * row, physical_memory_bytes()
        if need > have:
            log.warning("the limits let the maps outgrow this machine's memory", extra={
                "points": points, "gib_at_least": round(need / 2**30, 1),
                "gib_memory": round(have / 2**30, 1),
                "fix": "set limits.max_points_total, or lower limits.max_sessions or "
                       "limits.max_points_per_session"})
        allowed = min(lim.max_points_per_session, lim.max_points_total or math.inf)
        if max_blob_bytes is not None and allowed * row > max_blob_bytes:
            fits = max_blob_bytes // row
            log.warning("a session's snapshot can outgrow the store's largest value", extra={
                "max_points_per_session": allowed, "points_at_most": fits,
                "bytes_per_point_at_least": row, setting.replace("-", "_"): max_blob_bytes,
                "fix": f"set limits.max_points_per_session below {fits} (a snapshot takes "
                       f"{row} bytes a point and more), or raise {setting}"})

    def sessions(self) -> list[Session]:
        return sorted(self._open.values(), key=lambda s: s.created_unix)

    def total_points(self) -> int:
        return sum(s.map_points for s in list(self._open.values()))

    def create(self, request: pb.SessionConfig, *, proposed_id: str = "", principal: str = "",
               principal_max_sessions: int = 0) -> Session:
        """A new session; ``proposed_id`` (the client's, see docs/service.md) is adopted when
        well-formed and unused; ``principal`` owns it (at most ``principal_max_sessions``)."""
        cfg, k = effective_config(request, self.config, self.model_name)  # bad config first
        self.check_room()
        self.check_principal(principal, principal_max_sessions)
        self.check_points_room(int(cfg.max_points))
        try:
            seg = OnlineSegmenter(segmenter_config(cfg, k, self.config), model=self.model)
        except ValueError as e:
            raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
        session = Session(id=self._new_id(proposed_id), config=cfg, intrinsics=k,
                          segmenter=seg, principal=principal, runtime=self.runtime)
        self._open[session.id] = session
        log.info("session created", extra={"session": session.id, "session_name": cfg.name,
                                           "resolution": f"{k.width}x{k.height}",
                                           "points_per_frame": cfg.points_per_frame})
        return session

    def renew_id(self, session: Session, why: str) -> None:
        """Give a session just created a fresh random id (its proposed one is taken)."""
        proposed = session.id
        del self._open[proposed]
        session.id = secrets.token_hex(16)
        self._open[session.id] = session
        log.info("session id renewed", extra={"session": session.id, "proposed": proposed,
                                              "reason": why})

    def check_principal(self, principal: str, limit: int) -> None:
        """``RESOURCE_EXHAUSTED`` when ``principal`` holds ``limit`` open sessions (0: none),
        counting its resumes in flight."""
        owned = sum(s.principal == principal for s in self._open.values()) \
            + self._resuming[principal]
        if limit and owned >= limit:
            raise ServiceError(grpc.StatusCode.RESOURCE_EXHAUSTED,
                               f"max_sessions (principal): {principal!r} has {owned} sessions "
                               f"open, its limit; close one or retry later")

    def _new_id(self, proposed: str) -> str:
        if PROPOSED_ID.fullmatch(proposed) and proposed not in self._open \
                and proposed not in self._gone:
            return proposed
        return secrets.token_hex(16)

    def get(self, session_id: str, principal: str | None = None) -> Session:
        """The open session; ``ServiceError(NOT_FOUND)`` saying whether it was closed. With
        ``principal``, another principal's session is answered as an unknown id."""
        session = self._open.get(session_id)
        owner = session.principal if session is not None else self._gone_owner.get(session_id)
        if principal is None or owner == principal:  # another's: as an unknown id
            if session is not None:
                return session
            if why := self._gone.get(session_id):
                raise ServiceError(grpc.StatusCode.NOT_FOUND, f"session {session_id} was {why}")
        if not session_id:
            raise ServiceError(grpc.StatusCode.NOT_FOUND, "session_id: missing")
        raise ServiceError(grpc.StatusCode.NOT_FOUND, f"session {shown_id(session_id)} is unknown")

    def forget(self, session: Session) -> None:
        """A session closed itself: no longer open here, its id remembered as closed."""
        if self._open.get(session.id) is not session:
            return
        del self._open[session.id]
        self._gone[session.id] = session.closed_reason
        self._gone_owner[session.id] = session.principal
        while len(self._gone) > GONE_REMEMBERED:
            self._gone_owner.pop(self._gone.popitem(last=False)[0], None)
        log.info("session closed", extra={"session": session.id,
                                          "reason": session.closed_reason,
                                          "frames": session.frames_processed,
                                          "map_points": session.final[0]})

    def adopt(self, session: Session, held_points: int = 0) -> Session:
        """Open a session restored from a snapshot (``held_points``: what
        :meth:`holding_points` holds for it); the one open here when a concurrent resume
        won. ``RESOURCE_EXHAUSTED`` at ``max_sessions``."""
        current = self._open.get(session.id)
        if current is not None:
            current.epoch = max(current.epoch, session.epoch)  # this replica's latest claim
            return current
        self.check_room(session.id, max(0, self._resuming.total() - 1))  # less its own
        self.check_points_room(int(session.config.max_points), session.id, held_points)
        session.runtime = self.runtime
        self._open[session.id] = session
        self._gone.pop(session.id, None)
        log.info("session resumed", extra={"session": session.id,
                                           "last_index": session.last_index,
                                           "map_points": session.map_points})
        return session

    @contextlib.contextmanager
    def resuming(self, session_id: str, principal: str, principal_limit: int
                 ) -> Iterator[None]:
        """Check and hold a session's room (``max_sessions``, the principal's limit) while
        it is resumed from the store; ``RESOURCE_EXHAUSTED`` when there is none."""
        if session_id not in self._open:
            self.check_room(session_id)
            self.check_principal(principal, principal_limit)
        self._resuming[principal] += 1
        try:
            yield
        finally:
            self._resuming[principal] -= 1
            if not self._resuming[principal]:
                del self._resuming[principal]

    @contextlib.contextmanager
    def holding_points(self, max_points: int, session_id: str) -> Iterator[int]:
        """Check and hold room for a resumed session's ``max_points`` while it is resumed
        (none when it is open here already); yields what it holds."""
        self.check_points_room(max_points, session_id)
        held = 0 if session_id in self._open else max_points
        self._points_resuming += held
        try:
            yield held
        finally:
            self._points_resuming -= held

    def points_held(self) -> int:
        """Map points the open sessions (each its ``max_points``) and resumes hold room for."""
        return sum(int(s.config.max_points) for s in self._open.values()) \
            + self._points_resuming

    def check_points_room(self, max_points: int, session_id: str = "", held: int = 0
                          ) -> None:
        """``RESOURCE_EXHAUSTED`` when a session of ``max_points`` more would pass
        ``limits.max_points_total`` (``session_id``: one resumed, which holds its room if
        open already; ``held``: what is held for it)."""
        total = self.config.limits.max_points_total
        if not total or session_id in self._open:
            return
        free = total - (self.points_held() - held)
        if max_points > free:
            raise ServiceError(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"max_points_total: the open sessions hold room for {total - free} of the "
                f"server's {total} map points, and this one asks for {max_points} "
                f"(SessionConfig.max_points); ask for at most {max(free, 0)} or retry later")

    def check_room(self, session_id: str = "", held: int = -1) -> None:
        """``RESOURCE_EXHAUSTED`` when opening a session (``session_id``: one resumed,
        "" a new one) would pass ``max_sessions``; ``held``: rooms held for resumes
        (default all in flight; adoption passes one less, its own)."""
        limit = self.config.limits.max_sessions
        held = self._resuming.total() if held < 0 else held
        if session_id not in self._open and len(self._open) + held >= limit:
            then = f"cannot resume {session_id} here now" if session_id else \
                "close one or retry later"
            raise ServiceError(grpc.StatusCode.RESOURCE_EXHAUSTED,
                               f"max_sessions: {limit} sessions are open; {then}")

    def idle(self) -> list[Session]:
        """Open sessions idle for longer than the idle timeout, their actors not at work."""
        return [s for s in list(self._open.values()) if s.idle() and not s.busy]

    def stop(self) -> None:
        """The server stops: every session's actor ends."""
        for session in list(self._open.values()):
            session.stop()
