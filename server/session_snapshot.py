"""A :class:`Session` as a :class:`SessionSnapshot`, and back.

:func:`snapshot_of` takes a session's whole state between two frames; :func:`restored_session`
makes the session a snapshot describes, once :func:`check_model` has found this server's
model to be the one that wrote it. When and where snapshots are taken is
:mod:`fapc.server.resume`; their bytes and stores are :mod:`fapc.server.snapshots`.
"""

from __future__ import annotations

import time

import grpc

from fapc.model import FAPCNet
from fapc.pipeline import OnlineSegmenter
from fapc.server.errors import ServiceError
from fapc.server.sessions import Session
from fapc.server.snapshots import SessionSnapshot
from fapc.v1 import service_pb2 as pb
from fapc.wire import WireError, intrinsics_from_pb


def progress(session: Session) -> tuple[int, int, int, int, int]:
    """What a snapshot must cover anew: frames fused, dropped, skipped, last index, and
    frames rejected (a rejection changes the counters only, but a resumed session must
    report them as its writer did)."""
    return (session.frames_processed, session.frames_dropped, session.frames_skipped,
            session.last_index, session.frames_rejected)


def snapshot_progress(snap: SessionSnapshot) -> tuple[int, int, int, int, int]:
    """:func:`progress` of the session ``snap`` was taken of, when it was taken."""
    return (snap.frames_processed, snap.frames_dropped, snap.frames_skipped,
            snap.last_index, snap.frames_rejected)


def snapshot_of(session: Session, model_digest: str = "") -> SessionSnapshot:
    """Worker thread: the session's whole state, taken between two frames (``model_digest``:
    ``weights_digest`` of the model that computed it)."""
    with session.step_lock:
        seg = session.segmenter
        if seg is None:
            raise ServiceError(grpc.StatusCode.NOT_FOUND,
                               f"session {session.id} was {session.closed_reason}")
        return SessionSnapshot(
            session_id=session.id, principal=session.principal,
            config=session.config.SerializeToString(deterministic=True),
            created_unix=session.created_unix, frames_processed=session.frames_processed,
            frames_dropped=session.frames_dropped, frames_rejected=session.frames_rejected,
            frames_skipped=session.frames_skipped, last_index=session.last_index,
            taken_unix=time.time(), state=seg.state_bytes(), epoch=session.epoch,
            model_digest=model_digest)


def check_model(snap: SessionSnapshot, model_name: str, model_digest: str = "") -> None:
    """FAILED_PRECONDITION when the snapshot was made with another model than this one:
    another name, or other weights (``model_digest``; not checked where either side has
    none: a snapshot written before digests)."""
    model = pb.SessionConfig.FromString(snap.config).model
    if model != model_name:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"session {snap.session_id}: its snapshot was made with model "
                           f"{model!r}; this server runs {model_name!r}")
    if snap.model_digest and model_digest and snap.model_digest != model_digest:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"session {snap.session_id}: its snapshot was made with other "
                           f"weights of model {model!r} (sha256 {snap.model_digest[:12]}..., "
                           f"this server's {model_digest[:12]}...): the map's stored "
                           f"features need the writer's weights; resume it on a replica "
                           f"that runs them")


def restored_session(snap: SessionSnapshot, model: FAPCNet, model_name: str,
                     model_digest: str = "") -> Session:
    """Worker thread: the :class:`Session` a snapshot describes, its segmenter restored.

    ``ServiceError(FAILED_PRECONDITION)`` when this server cannot continue it (another
    model or weights, a state its pipeline cannot read).
    """
    check_model(snap, model_name, model_digest)
    cfg = pb.SessionConfig.FromString(snap.config)
    refuse = grpc.StatusCode.FAILED_PRECONDITION
    try:
        k = intrinsics_from_pb(cfg.intrinsics, "intrinsics")
        seg = OnlineSegmenter.from_state_bytes(snap.state, model=model)
    except (WireError, ValueError) as e:
        raise ServiceError(refuse, f"session {snap.session_id}: its snapshot cannot be "
                                   f"restored here: {e}") from None
    session = Session(
        id=snap.session_id, config=cfg, intrinsics=k, segmenter=seg,
        created_unix=snap.created_unix, frames_processed=snap.frames_processed,
        frames_dropped=snap.frames_dropped, frames_rejected=snap.frames_rejected,
        frames_skipped=snap.frames_skipped, last_index=snap.last_index,
        principal=snap.principal)
    session.snapshot_index = snap.last_index
    session.snapshot_mark = progress(session)
    return session
