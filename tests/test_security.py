"""Security: TLS and mTLS with a CA made here, bearer tokens -> principals, session
ownership (another principal's session is NOT_FOUND exactly like an unknown id),
per-principal limits (sessions, frame rate, message size), client-proposed session ids.

Real servers on port 0 with the untrained light network, the real client library.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import secrets

import grpc
import pytest
from _pki import ALICE, BOB, CA, principals_file
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fapc.client import (
    AsyncClient,
    Client,
    FapcError,
    PreconditionFailed,
    ServerBusy,
    ServerUnavailable,
    SessionNotFound,
    SnapshotCorrupt,
    session_config,
)
from fapc.data.synthetic import SyntheticScan
from fapc.server import MetricsConfig, ServerConfig, WorkersConfig, create_server
from fapc.server.auth import RateBuckets, hash_token, parse_principals
from fapc.server.config import AuthConfig, SnapshotConfig, TlsConfig
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc

W, H = 80, 60


# ------------------------------------------------------------------ certificates (tests/_pki.py)

@pytest.fixture(scope="module")
def ca():
    return CA("fapc test CA")


@pytest.fixture(scope="module")
def pki(ca, tmp_path_factory):
    """Files of the server's certificate and the CA (client certificates stay in memory)."""
    folder = tmp_path_factory.mktemp("pki")
    server = ca.issue("localhost", server=True)
    paths = {"cert": folder / "server.pem", "key": folder / "server.key",
             "ca": folder / "ca.pem"}
    paths["cert"].write_bytes(server.cert)
    paths["key"].write_bytes(server.key)
    paths["ca"].write_bytes(ca.pem)
    return paths


# ------------------------------------------------------------------ servers

@pytest.fixture(scope="module")
def frames():
    return list(SyntheticScan(5, num_frames=4, width=W, height=H))


def config(tls: TlsConfig | None = None, auth: AuthConfig | None = None,
           snapshots: SnapshotConfig | None = None) -> ServerConfig:
    return ServerConfig(host="127.0.0.1", port=0, grace_s=0.5, metrics=MetricsConfig(port=-1),
                        workers=WorkersConfig(workers=2, torch_threads=1),
                        tls=tls or TlsConfig(), auth=auth or AuthConfig(),
                        snapshots=snapshots or SnapshotConfig())


@contextlib.asynccontextmanager
async def serving(model, cfg: ServerConfig):
    server, port = await create_server(cfg, model=model, model_name="untrained")
    try:
        yield f"localhost:{port}"
    finally:
        await server.stop(0)


async def points_of(client: AsyncClient, session) -> int:
    return (await client.get_session(session)).map_points


async def stream_all(client: AsyncClient, session, frames, **kw) -> list:
    return [r async for r in client.stream(session, frames, **kw)]


async def sync_stream(target: str, token: str, session, frames, got=None, **kw) -> list:
    """Stream with the sync client in a thread. A stream the server ends early is read
    with it: grpc.aio's client may report such a status as INTERNAL when a write was
    still in flight (grpc/grpc#36066), the sync client reports the server's status."""
    got = [] if got is None else got

    def run() -> list:
        with Client(target, token=token) as client:
            for result in client.stream(session, frames, **kw):
                got.append(result.frame_index)
        return got

    return await asyncio.to_thread(run)


# ------------------------------------------------------------------ TLS and mTLS

async def test_tls_serves_clients_that_trust_the_ca_only(model, frames, pki, ca):
    tls = TlsConfig(cert_file=str(pki["cert"]), key_file=str(pki["key"]))
    async with serving(model, config(tls)) as target:
        async with AsyncClient(target, root_certificates=pki["ca"]) as client:
            session = await client.create_session(frames[0].intrinsics, points_per_frame=128)
            results = await stream_all(client, session, frames[:2])
            assert [r.frame_index for r in results] == [0, 1] and results[-1].map_points > 0
        other_ca = CA("someone else")
        async with AsyncClient(target, root_certificates=other_ca.pem, timeout=5) as client:
            with pytest.raises(ServerUnavailable):
                await client.list_sessions()
        async with AsyncClient(target, timeout=5) as plaintext:
            with pytest.raises(ServerUnavailable):
                await plaintext.list_sessions()


async def test_mtls_requires_a_client_certificate_of_the_ca(model, frames, pki, ca, tmp_path):
    tls = TlsConfig(cert_file=str(pki["cert"]), key_file=str(pki["key"]),
                    client_ca_file=str(pki["ca"]))
    auth = AuthConfig(principals_file=principals_file(tmp_path), cert_principals=True)
    async with serving(model, config(tls, auth)) as target:
        bob_cert, carol_cert = ca.issue("bob-laptop"), ca.issue("carol")
        async with AsyncClient(target, root_certificates=pki["ca"],
                               certificate_chain=bob_cert.cert, private_key=bob_cert.key
                               ) as bob:
            session = await bob.create_session(frames[0].intrinsics, points_per_frame=128)
            await stream_all(bob, session, frames[:1])
        # bob's token reaches the session his certificate created: the same principal
        async with AsyncClient(target, root_certificates=pki["ca"], token=BOB,
                               certificate_chain=carol_cert.cert, private_key=carol_cert.key
                               ) as bob_by_token:
            assert (await bob_by_token.get_session(session)).frames_processed == 1
        # carol is not in the file; with cert_principals her certificate's CN is a principal
        async with AsyncClient(target, root_certificates=pki["ca"],
                               certificate_chain=carol_cert.cert, private_key=carol_cert.key
                               ) as carol:
            assert await carol.list_sessions() == []
            with pytest.raises(SessionNotFound):
                await carol.get_session(session)
        # a certificate named like a principal of the file is not that principal (its
        # certificates are its cert_names), nor a new one sharing its name and sessions
        for name in ("alice", "bob"):
            named = ca.issue(name)
            async with AsyncClient(target, root_certificates=pki["ca"],
                                   certificate_chain=named.cert, private_key=named.key) as c:
                with pytest.raises(FapcError) as err:
                    await c.list_sessions()
                assert err.value.code == grpc.StatusCode.UNAUTHENTICATED, name
        stranger = CA("stranger").issue("bob-laptop")  # right name, wrong CA
        async with AsyncClient(target, root_certificates=pki["ca"], timeout=5,
                               certificate_chain=stranger.cert, private_key=stranger.key) as c:
            with pytest.raises(ServerUnavailable):
                await c.list_sessions()
        async with AsyncClient(target, root_certificates=pki["ca"], timeout=5) as no_cert:
            with pytest.raises(ServerUnavailable):
                await no_cert.list_sessions()


# ------------------------------------------------------------------ tokens and ownership

async def test_tokens_authenticate_and_health_needs_none(model, tmp_path):
    auth = AuthConfig(principals_file=principals_file(tmp_path))
    async with serving(model, config(auth=auth)) as target:
        for token in (None, "wrong-token"):
            async with AsyncClient(target, token=token) as client:
                with pytest.raises(FapcError) as err:
                    await client.server_info()
                assert err.value.code == grpc.StatusCode.UNAUTHENTICATED
                assert "authorization" in err.value.details
        async with AsyncClient(target, token=ALICE) as alice:
            assert (await alice.server_info()).serving
        async with grpc.aio.insecure_channel(target) as channel:
            health = health_pb2_grpc.HealthStub(channel)
            reply = await health.Check(health_pb2.HealthCheckRequest(service=""))
            assert reply.status == health_pb2.HealthCheckResponse.SERVING


@pytest.mark.parametrize("headers, who", [
    ((f"Bearer {ALICE}",), "alice"),
    ((f"bearer {ALICE}",), "alice"),  # RFC 6750: the scheme is case-insensitive
    ((f"Bearer  {ALICE}",), "alice"),  # 1*SP between scheme and token
    ((f"Bearer {ALICE} ",), "alice"),  # HTTP's optional white space after a value
    ((f"Basic {ALICE}",), None), (("Bearer",), None), (("Bearer  ",), None), ((ALICE,), None),
    ((f"Bearer {ALICE}", f"Bearer {BOB}"), "2 headers"),  # was alice
    ((f"Bearer {BOB}", f"Bearer {ALICE}"), "2 headers"),
    ((f"Bearer {ALICE}", f"Bearer {ALICE}"), "2 headers"),
])
async def test_bearer_header_forms_and_two_headers_are_refused(model, frames, tmp_path,
                                                                headers, who):
    """"alice's header followed by bob's" authenticated as alice: whichever header a
    proxy or library puts first decided who the caller was."""
    auth = AuthConfig(principals_file=principals_file(tmp_path))
    async with serving(model, config(auth=auth)) as target, \
            grpc.aio.insecure_channel(target) as channel, \
            AsyncClient(target, token=ALICE) as alice:
        session = await alice.create_session(frames[0].intrinsics)
        stub = pb_grpc.SegmentationServiceStub(channel)
        metadata = tuple(("authorization", value) for value in headers)
        if who == "alice":  # alice's sessions, hers only
            listed = await stub.ListSessions(pb.ListSessionsRequest(), metadata=metadata)
            assert [s.session_id for s in listed.sessions] == [session.id]
            return
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await stub.ListSessions(pb.ListSessionsRequest(), metadata=metadata)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert err.value.details().startswith("authorization: ")
        if who:
            assert "2 headers in one request; send one 'Bearer <token>'" in err.value.details()


async def test_unparseable_requests_are_unauthenticated_before_they_are_invalid(model,
                                                                              tmp_path):
    """Unparseable bytes answered UNKNOWN even without a token: gRPC's deserialiser ran
    before the interceptors."""
    auth = AuthConfig(principals_file=principals_file(tmp_path))
    garbage = b"\xff\xff\xff\x0f"
    async with serving(model, config(auth=auth)) as target, \
            grpc.aio.insecure_channel(target) as channel:
        calls = {name: channel.unary_unary(f"/fapc.v1.SegmentationService/{name}")
                 for name in ("CreateSession", "GetSession", "ListSessions", "ResumeSession")}
        get_map = channel.unary_stream("/fapc.v1.SegmentationService/GetMap")
        frames = channel.stream_stream("/fapc.v1.SegmentationService/StreamFrames")
        calls["GetMap"] = lambda data, metadata: get_map(data, metadata=metadata).read()
        calls["StreamFrames"] = lambda data, metadata: frames(
            iter([data]), metadata=metadata).read()
        for name, call in calls.items():
            for token, code in ((None, grpc.StatusCode.UNAUTHENTICATED),
                                (ALICE, grpc.StatusCode.INVALID_ARGUMENT)):
                metadata = (("authorization", f"Bearer {token}"),) if token else ()
                with pytest.raises(grpc.aio.AioRpcError) as err:
                    await call(garbage, metadata=metadata)
                assert err.value.code() == code, (name, token, err.value)


async def test_another_principals_session_is_not_found_like_an_unknown_id(model, frames,
                                                                          tmp_path):
    auth = AuthConfig(principals_file=principals_file(tmp_path))
    async with serving(model, config(auth=auth)) as target, \
            AsyncClient(target, token=ALICE) as alice, AsyncClient(target, token=BOB) as bob:
        session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
        await stream_all(alice, session, frames[:2])
        before = await points_of(alice, session)
        unknown = secrets.token_hex(16)
        calls = {
            "get": lambda c, s: c.get_session(s),
            "map": lambda c, s: c.get_map(s),
            "watch": lambda c, s: anext(c.watch(s)),
            "stream": lambda c, s: sync_stream(target, BOB, s, frames[2:]),
            "close": lambda c, s: c.close_session(s),
        }
        for name, call in calls.items():
            messages = []
            for sid in (session.id, unknown):
                with pytest.raises(SessionNotFound) as err:
                    await call(bob, sid)
                messages.append(err.value.details.replace(sid, "<id>"))
            assert messages[0] == messages[1], name  # nothing tells the two apart
        assert [s.id for s in await alice.list_sessions()] == [session.id]
        assert await bob.list_sessions() == []
        assert await points_of(alice, session) == before  # bob changed nothing
        await alice.close_session(session)
        with pytest.raises(SessionNotFound) as err:
            await bob.get_session(session)
        assert "closed" not in err.value.details
        with pytest.raises(SessionNotFound) as err:
            await alice.get_session(session)
        assert "closed by the client" in err.value.details


async def test_a_resumed_session_stays_its_owners_on_another_replica(model, frames, tmp_path):
    """Two servers sharing a snapshot folder: only the owner resumes the session on the
    second; another principal gets NOT_FOUND exactly as for an id never issued; a resumed
    session counts against the owner's session limit."""
    auth = AuthConfig(principals_file=principals_file(tmp_path, alice={"max_sessions": 1}))
    shared = SnapshotConfig(store="dir", path=str(tmp_path / "store"), every_frames=1)
    async with serving(model, config(auth=auth, snapshots=shared)) as first, \
            serving(model, config(auth=auth, snapshots=shared)) as second:
        async with AsyncClient(first, token=ALICE) as alice:
            session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
            await stream_all(alice, session, frames[:2], reconnect=None)
            points = await points_of(alice, session)
        async with AsyncClient(second, token=BOB) as bob:
            messages = []
            for sid in (session.id, secrets.token_hex(16)):
                with pytest.raises(SessionNotFound) as err:
                    await bob.resume_session(sid)
                messages.append(err.value.details.replace(sid, "<id>"))
            assert messages[0] == messages[1]
            assert await bob.list_sessions() == []
        async with AsyncClient(second, token=ALICE) as alice:
            other = await alice.create_session(frames[0].intrinsics)
            with pytest.raises(ServerBusy, match="max_sessions"):
                await alice.resume_session(session)
            await alice.close_session(other)
            resumed = await alice.resume_session(session)
            assert resumed.id == session.id and resumed.last_frame_index == 1
            assert await points_of(alice, session) == points


async def test_another_principals_unresumable_snapshot_is_not_found_too(model, frames,
                                                                       tmp_path):
    """A snapshot of another format version, or one filed under another session's id, was
    answered before its owner was compared: FAILED_PRECONDITION or DATA_LOSS told another
    principal that the session exists, and DATA_LOSS named the owner's other session."""
    import shutil

    import fapc.server.snapshots as snapshots_module
    from fapc.server.snapshots import LocalDirStore, decode_snapshot, encode_snapshot

    auth = AuthConfig(principals_file=principals_file(tmp_path))
    shared = SnapshotConfig(store="dir", path=str(tmp_path / "store"), every_frames=1)
    store = LocalDirStore(tmp_path / "store")
    async with serving(model, config(auth=auth, snapshots=shared)) as first, \
            serving(model, config(auth=auth, snapshots=shared)) as target:
        async with AsyncClient(first, token=ALICE) as alice:
            old = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
            other = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
            for session in (old, other):
                await stream_all(alice, session, frames[:1], reconnect=None)
        snap = decode_snapshot(store.get(old.id), "test")
        original = snapshots_module.VERSION
        snapshots_module.VERSION = 2  # written by a newer release
        try:
            store.file(old.id).write_bytes(encode_snapshot(snap))
        finally:
            snapshots_module.VERSION = original
        shutil.copy(store.file(other.id), store.file(filed := secrets.token_hex(16)))
        async with AsyncClient(target, token=BOB) as bob:
            messages = []
            for sid in (old.id, filed, secrets.token_hex(16)):
                with pytest.raises(SessionNotFound) as err:
                    await bob.resume_session(sid)
                messages.append(err.value.details.replace(sid, "<id>"))
            assert messages[0] == messages[1] == messages[2]
            assert other.id not in "".join(messages)
        async with AsyncClient(target, token=ALICE) as alice:  # the owner is told why
            with pytest.raises(PreconditionFailed, match="format version 2"):
                await alice.resume_session(old.id)
            with pytest.raises(SnapshotCorrupt, match="filed under another session's id"):
                await alice.resume_session(filed)


async def test_another_principals_snapshot_is_refused_from_its_header_alone(model, frames,
                                                                          tmp_path):
    """ResumeSession read and verified the whole of another principal's snapshot before it
    compared the owner: 5.8 ms against 2.4 ms for an unknown id, and a torn blob answered
    DATA_LOSS, both telling that the id has a snapshot. Now one read of the blob's first
    bytes answers both alike, whatever the rest holds."""
    auth = AuthConfig(principals_file=principals_file(tmp_path))
    shared = SnapshotConfig(store="dir", path=str(tmp_path / "store"), every_frames=1)
    async with serving(model, config(auth=auth, snapshots=shared)) as first, \
            serving(model, config(auth=auth, snapshots=shared)) as target:
        async with AsyncClient(first, token=ALICE) as alice:
            session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
            await stream_all(alice, session, frames[:1], reconnect=None)
        path = tmp_path / "store" / f"{session.id}.snap"
        blob = bytearray(path.read_bytes())
        blob[-1] ^= 0xFF  # the map's last byte: the checksum fails, the header is intact
        path.write_bytes(bytes(blob))
        async with AsyncClient(target, token=BOB) as bob:
            messages = []
            for sid in (session.id, secrets.token_hex(16)):
                with pytest.raises(SessionNotFound) as err:
                    await bob.resume_session(sid)
                messages.append(err.value.details.replace(sid, "<id>"))
            assert messages[0] == messages[1]
        async with AsyncClient(target, token=ALICE) as alice:  # the owner is told why
            with pytest.raises(SnapshotCorrupt, match="checksum mismatch"):
                await alice.resume_session(session)


async def test_resumes_at_once_cannot_pass_the_principals_session_limit(model, frames,
                                                                          tmp_path):
    """Each resume checked the limit before its awaits on the store and was opened after
    them, so resumes in flight together all passed the check."""
    auth = AuthConfig(principals_file=principals_file(tmp_path, alice={"max_sessions": 1}))
    kept = SnapshotConfig(store="dir", path=str(tmp_path / "store"), keep_on_close=True)
    async with serving(model, config(auth=auth, snapshots=kept)) as target, \
            AsyncClient(target, token=ALICE) as alice:
        sessions = []
        for _ in range(3):
            session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
            await alice.close_session(session)  # its snapshot is kept: resumable
            sessions.append(session)
        outcomes = await asyncio.gather(*(alice.resume_session(s) for s in sessions),
                                        return_exceptions=True)
        refused = [o for o in outcomes if isinstance(o, ServerBusy)]
        assert len(refused) == 2 and all("max_sessions (principal)" in e.details
                                         for e in refused), outcomes
        assert len(await alice.list_sessions()) == 1


# ------------------------------------------------------------------ per-principal limits

async def test_session_limit_per_principal(model, frames, tmp_path):
    auth = AuthConfig(principals_file=principals_file(tmp_path, alice={"max_sessions": 1}))
    async with serving(model, config(auth=auth)) as target, \
            AsyncClient(target, token=ALICE) as alice, AsyncClient(target, token=BOB) as bob:
        first = await alice.create_session(frames[0].intrinsics)
        with pytest.raises(ServerBusy) as err:
            await alice.create_session(frames[0].intrinsics)
        assert err.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_sessions (principal)" in err.value.details and "alice" in err.value.details
        await bob.create_session(frames[0].intrinsics)  # bob is not held back by alice
        await bob.create_session(frames[0].intrinsics)
        await alice.close_session(first)
        await alice.create_session(frames[0].intrinsics)  # a slot again


async def test_frame_rate_per_principal_ends_the_stream_after_the_budget(model, frames,
                                                                         tmp_path):
    # 2 frames of burst, then one frame per 100 s: the third frame is over the budget
    auth = AuthConfig(principals_file=principals_file(tmp_path, alice={"max_fps": 0.01}),
                      burst_s=200.0)
    async with serving(model, config(auth=auth)) as target, \
            AsyncClient(target, token=ALICE) as alice, AsyncClient(target, token=BOB) as bob:
        session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
        got: list[int] = []
        with pytest.raises(ServerBusy) as err:
            await sync_stream(target, ALICE, session, frames, got)
        assert got == [0, 1]
        assert "max_fps" in err.value.details and "alice" in err.value.details
        info = await alice.get_session(session)
        assert info.frames_processed == 2 and not info.streaming
        other = await bob.create_session(frames[0].intrinsics, points_per_frame=128)
        assert len(await stream_all(bob, other, frames)) == len(frames)


async def test_message_size_per_principal(model, frames, tmp_path):
    auth = AuthConfig(principals_file=principals_file(
        tmp_path, alice={"max_message_bytes": 4000}))
    async with serving(model, config(auth=auth)) as target, \
            AsyncClient(target, token=ALICE) as alice, AsyncClient(target, token=BOB) as bob:
        session = await alice.create_session(frames[0].intrinsics, points_per_frame=128)
        with pytest.raises(ServerBusy) as err:
            await sync_stream(target, ALICE, session, frames[:1], encoding="raw",
                              depth_encoding="raw")
        assert "max_message_bytes" in err.value.details and "4000" in err.value.details
        assert (await alice.get_session(session)).frames_processed == 0
        other = await bob.create_session(frames[0].intrinsics, points_per_frame=128)
        await stream_all(bob, other, frames[:1], encoding="raw", depth_encoding="raw")


def test_rate_buckets_match_a_frame_by_frame_reference():
    now = [0.0]
    buckets = RateBuckets(burst_s=1.5, clock=lambda: now[0])
    rate, capacity = 4.0, 6.0
    tokens, last, times = capacity, 0.0, [i * 0.09 for i in range(60)]
    for t in times:
        now[0] = t
        # reference: refill since the last attempt, capped, spend one if there is one
        tokens = min(capacity, tokens + (t - last) * rate)
        last = t
        expect = tokens >= 1.0
        tokens -= 1.0 if expect else 0.0
        assert buckets.take("a", rate) == expect, t
    assert buckets.take("b", rate)  # principals do not share a bucket
    assert all(buckets.take("c", 0.0) for _ in range(1000))  # 0 = no limit


# ------------------------------------------------------------------ ids and config

async def test_proposed_session_id_adopted_only_when_well_formed_and_unused(model, frames,
                                                                         caplog):
    async with serving(model, config()) as target, \
            grpc.aio.insecure_channel(target) as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        cfg = session_config(frames[0].intrinsics)
        mine = secrets.token_hex(16)
        created = await stub.CreateSession(cfg, metadata=(("x-fapc-session", mine),))
        assert created.session_id == mine
        again = await stub.CreateSession(cfg, metadata=(("x-fapc-session", mine),))
        for bad in ("short", mine.upper(), mine + "0", "../" + mine[3:]):
            other = await stub.CreateSession(cfg, metadata=(("x-fapc-session", bad),))
            assert other.session_id not in (bad, mine)
        assert again.session_id != mine and len(again.session_id) == 32
        async with AsyncClient(target) as client:  # the library proposes and gets its id
            with caplog.at_level("WARNING", logger="fapc.client"):
                session = await client.create_session(frames[0].intrinsics)
            assert re.fullmatch("[0-9a-f]{32}", session.id)
            assert "did not adopt the proposed session id" not in caplog.text


def test_security_config_errors_name_the_setting(tmp_path):
    with pytest.raises(ValueError, match=r"tls\.cert_file and tls\.key_file"):
        TlsConfig(cert_file="a.pem")
    with pytest.raises(ValueError, match=r"tls\.client_ca_file"):
        TlsConfig(client_ca_file="ca.pem")
    with pytest.raises(ValueError, match=r"auth\.max_fps"):
        AuthConfig(max_fps=-1)
    with pytest.raises(ValueError, match="token_sha256"):
        parse_principals({"principals": {"a": {"token_sha256": ["abc"]}}}, AuthConfig())
    with pytest.raises(ValueError, match="unknown keys"):
        parse_principals({"principals": {"a": {"tokens": ["x"]}}}, AuthConfig())
    with pytest.raises(ValueError, match="also 'a'"):
        digest = hash_token("t")
        parse_principals({"principals": {"a": {"token_sha256": [digest]},
                                         "b": {"token_sha256": [digest]}}}, AuthConfig())
    with pytest.raises(ValueError, match=r"tls\.key_file"):
        from fapc.server.tls import server_credentials
        server_credentials(TlsConfig(cert_file=str(tmp_path / "x"), key_file=str(tmp_path / "y")))
    with pytest.raises(ValueError, match="root_certificates"):
        AsyncClient("localhost:1", root_certificates=b"not pem")
