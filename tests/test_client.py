"""The client library against a real server: sync client (server on its own loop in a
thread), asyncio client, replay of a ScanNet folder on disk, errors, PLY, the TLS name
override (a server whose certificate names another host than the one dialled)."""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _pki import CA
from _servers import ThreadServer

from fapc.client import (
    AsyncClient,
    Cancelled,
    Client,
    FapcError,
    InvalidFrame,
    MessageTooLarge,
    PreconditionFailed,
    ReconnectPolicy,
    ServerBusy,
    ServerUnavailable,
    SessionNotFound,
    read_ply,
    write_ply,
)
from fapc.client._errors import error_for, from_rpc_error
from fapc.client.replay import Pacer, SendClock, until
from fapc.data import DatasetError
from fapc.data.scannet import ScanNetWriter
from fapc.data.synthetic import SyntheticScan
from fapc.server import LimitsConfig, MetricsConfig, ServerConfig, WorkersConfig
from fapc.server.config import TlsConfig

W, H = 80, 60


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(5, num_frames=4, width=W, height=H)


@pytest.fixture(scope="module")
def server(model):
    config = ServerConfig(host="127.0.0.1", port=0, metrics=MetricsConfig(port=-1),
                          workers=WorkersConfig(workers=2, torch_threads=1),
                          limits=LimitsConfig(max_sessions=4))
    running = ThreadServer(model, config)
    yield running
    running.stop()


@pytest.fixture
def client(server):
    with Client(f"127.0.0.1:{server.port}") as c:
        yield c
        for s in c.list_sessions():
            c.close_session(s.id)


def test_replay_yields_typed_results_and_the_map_writes_ply(client, scan, tmp_path):
    replay = client.replay(scan, points_per_frame=300, name="kitchen", label_image=True)
    results = list(replay)
    assert [r.frame_index for r in results] == [0, 1, 2, 3]
    for r in results:
        assert r.status == "processed" and r.error is None
        assert r.point_ids.dtype == np.int64 and r.xyz.shape == (r.num_points, 3)
        assert r.labels.dtype == np.uint8 and r.labels.max() < 20
        assert np.all((r.confidence >= 0) & (r.confidence <= 1))
        assert r.label_image.shape == (H, W) and r.latency_ms > 0
    info = client.get_session(replay.session_id)
    assert (info.name, info.frames_processed, info.map_points) == ("kitchen", 4,
                                                                   results[-1].map_points)
    whole = client.get_map(replay.session)
    assert len(whole) == info.map_points
    assert set(results[-1].point_ids.tolist()) <= set(range(len(whole)))
    np.testing.assert_array_equal(whole.xyz[results[-1].point_ids], results[-1].xyz)
    assert whole.frames_observed.max() <= 4 and (whole.frames_observed >= 1).all()
    np.testing.assert_array_equal(whole.point_ids, np.arange(len(whole)))
    chunked = client.get_map(replay.session_id, max_points_per_chunk=97)
    np.testing.assert_array_equal(chunked.xyz, whole.xyz)
    rows = read_ply(whole.write_ply(tmp_path / "map.ply"))
    assert len(rows) == len(whole)
    np.testing.assert_array_equal(rows["label"], whole.labels)
    np.testing.assert_array_equal(np.stack([rows["x"], rows["y"], rows["z"]], 1), whole.xyz)
    np.testing.assert_array_equal(rows["confidence"], whole.confidence)


def test_replay_of_a_scannet_folder_on_disk(client, scan, tmp_path):
    with ScanNetWriter(tmp_path / "scene0005_00", scan.intrinsics) as writer:
        for frame in scan:
            writer.write(frame)
    results = list(client.replay(str(tmp_path / "scene0005_00"), encoding="png",
                                 depth_encoding="raw", points_per_frame=200))
    assert [r.status for r in results] == ["processed"] * len(scan)


def test_replay_of_bare_frames_takes_the_first_frames_camera(client, scan):
    """A source that declares no camera (a generator of frames) gets a session with the
    first frame's; an empty one is refused before a session is made."""
    sessions = len(client.list_sessions())
    replay = client.replay((f for f in scan), points_per_frame=200)
    assert [r.status for r in replay] == ["processed"] * len(scan)
    assert replay.session.intrinsics == scan.intrinsics  # the effective config, as echoed
    with pytest.raises(ValueError, match="source has no frames"):
        client.replay(iter(()))
    assert len(client.list_sessions()) == sessions + 1


def test_replay_of_a_live_source_streams_its_frames_as_they_come(client, scan):
    """A generator that gives its next frame only once the first has been answered (a
    live camera feeding on results): replay takes the camera from the first frame and
    streams at once, instead of reading the source to its end first (which never ends)."""
    answered = threading.Event()

    def live():
        yield scan[0]
        assert answered.wait(10), "the source was read to its end before streaming"
        yield from (scan[i] for i in range(1, len(scan)))

    replay = client.replay(live(), points_per_frame=200)
    assert next(replay).frame_index == 0
    answered.set()
    assert [r.frame_index for r in replay] == list(range(1, len(scan)))


async def test_async_replay_of_an_async_source_takes_the_first_frames_camera(server, scan):
    """An async generator of frames (stream() takes one) replays as a sync one does; an
    empty one is refused before a session is made."""
    async def live():
        for i in range(len(scan)):
            await asyncio.sleep(0)
            yield scan[i]

    async def nothing():
        return
        yield

    async with AsyncClient(f"127.0.0.1:{server.port}") as client:
        session, results = await client.replay(live(), points_per_frame=200)
        assert [r.frame_index async for r in results] == list(range(len(scan)))
        assert session.intrinsics == scan.intrinsics
        with pytest.raises(ValueError, match="source has no frames"):
            await client.replay(nothing())
        await client.close_session(session)


def test_session_calls_and_errors_are_the_librarys_own(client, scan):
    session = client.create_session(scan.intrinsics, points_per_frame=200)
    assert session.intrinsics == scan.intrinsics and session.limits.max_sessions == 4
    info = client.server_info()
    assert info.model == "untrained" and info.serving and info.load["sessions"] >= 1
    assert info.class_names[:2] == ("wall", "floor") and info.palette.shape == (20, 3)
    assert [s.id for s in client.list_sessions()] == [session.id]
    frames = list(scan)
    assert len(list(client.stream(session, frames[:2]))) == 2
    with pytest.raises(PreconditionFailed, match="index") as e:
        list(client.stream(session, frames[1:2]))
    assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION
    assert e.value.__suppress_context__  # raised from None: no grpc traceback chained
    wrong = SyntheticScan(5, num_frames=1, width=2 * W, height=2 * H)[0]
    with pytest.raises(InvalidFrame, match="does not match"):
        list(client.stream(session, [replace(wrong, index=9)]))
    final = client.close_session(session)
    assert final.frames_processed == 2 and final.frames_rejected == 2
    with pytest.raises(SessionNotFound, match="closed"):
        client.get_session(session.id)
    with pytest.raises(SessionNotFound):
        list(client.stream(session, frames[2:3]))
    with pytest.raises(ValueError, match="backlog must be one of"):  # checked before sending
        client.create_session(scan.intrinsics, backlog="sometimes")
    with pytest.raises(ValueError, match="encoding must be one of"):
        client.stream(session, frames, encoding="webp")


def test_a_failing_frame_source_raises_its_own_error_after_the_frames_before(client, scan):
    def broken():
        yield scan[0]
        yield scan[1]
        raise DatasetError("depth file is missing", path="depth/2.png", frame=2)

    session = client.create_session(scan.intrinsics, points_per_frame=200)
    got = []
    with pytest.raises(DatasetError, match=r"depth/2\.png: frame 2: depth file is missing"):
        for r in client.stream(session, broken()):
            got.append(r.frame_index)
    assert got == [0, 1]
    assert client.get_session(session).frames_processed == 2


async def test_async_stream_reraises_the_sources_error(server, scan):
    async def broken():
        yield scan[0]
        raise DatasetError("colour image is corrupt", frame=1)

    async with AsyncClient(f"127.0.0.1:{server.port}") as client:
        session = await client.create_session(scan.intrinsics, points_per_frame=200)
        got = []
        with pytest.raises(DatasetError, match="corrupt"):
            async for r in client.stream(session, broken()):
                got.append(r.frame_index)
        assert got == [0]
        await client.close_session(session)


def test_report_policy_gives_rejected_results_and_the_stream_goes_on(client, scan):
    frames = list(scan)
    session = client.create_session(scan.intrinsics, points_per_frame=200,
                                    frame_errors="report")
    bad = replace(frames[1], depth=np.zeros_like(frames[1].depth))
    results = list(client.stream(session, [frames[0], bad, frames[2]]))
    assert [r.status for r in results] == ["processed", "rejected", "processed"]
    assert isinstance(results[1].error, InvalidFrame) and "depth" in str(results[1].error)


def test_server_limits_become_server_busy(client, scan):
    for _ in range(4):
        client.create_session(scan.intrinsics)
    with pytest.raises(ServerBusy, match="max_sessions"):
        client.create_session(scan.intrinsics)


def test_get_map_chunks_fit_a_small_client_limit(server, scan):
    with Client(f"127.0.0.1:{server.port}", max_message_bytes=80 * 1024) as small:
        session = small.create_session(scan.intrinsics, points_per_frame=2000)
        list(small.stream(session, scan, encoding="png"))
        whole = small.get_map(session)  # > 80 KiB of points: several chunks, each under it
        assert len(whole) * 24 > 80 * 1024
        assert len(whole) == small.get_session(session).map_points
        small.close_session(session)


def test_unreachable_server_is_a_fapc_error():
    with Client("127.0.0.1:1", timeout=2.0) as c, pytest.raises(FapcError) as e:
        c.server_info()
    assert e.value.code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


async def test_async_client_replays_and_reads_the_map(server, scan):
    async with AsyncClient(f"127.0.0.1:{server.port}") as client:
        session, results = await client.replay(scan, points_per_frame=250, backlog="latest")
        got = [r async for r in results]
        assert [r.frame_index for r in got] == [0, 1, 2, 3]
        assert all(r.status in ("processed", "dropped") for r in got)
        assert got[-1].status == "processed"  # the newest frame is never dropped
        whole = await client.get_map(session)
        assert len(whole) == got[-1].map_points
        assert (await client.get_session(session)).frames_dropped == got[-1].frames_dropped
        await client.close_session(session)
        with pytest.raises(SessionNotFound):
            await client.get_map(session)


@pytest.fixture(scope="module")
def named_tls(model, tmp_path_factory):
    """A TLS server whose certificate names ``fapc.test`` only; (its port, the CA's PEM)."""
    ca, folder = CA("fapc client test CA"), tmp_path_factory.mktemp("named-tls")
    pem = ca.issue("fapc.test", server=True, names=["fapc.test"])
    (folder / "cert.pem").write_bytes(pem.cert)
    (folder / "key.pem").write_bytes(pem.key)
    config = ServerConfig(host="127.0.0.1", port=0, metrics=MetricsConfig(port=-1),
                          workers=WorkersConfig(workers=1, torch_threads=1),
                          tls=TlsConfig(cert_file=str(folder / "cert.pem"),
                                        key_file=str(folder / "key.pem")))
    running = ThreadServer(model, config)
    yield running.port, ca.pem
    running.stop()


def test_server_name_reaches_a_certificate_naming_another_host(named_tls, scan):
    port, ca_pem = named_tls
    target = f"127.0.0.1:{port}"  # the certificate does not name 127.0.0.1
    with Client(target, root_certificates=ca_pem, timeout=5) as plain, pytest.raises(
            ServerUnavailable):
        plain.server_info()  # the handshake checks 127.0.0.1 against "fapc.test"
    with Client(target, root_certificates=ca_pem, timeout=5, server_name="other.test") as c, \
            pytest.raises(ServerUnavailable):
        c.server_info()  # a name the certificate does not carry either
    with Client(target, root_certificates=ca_pem, server_name="fapc.test") as client:
        assert client.server_name == "fapc.test"
        session = client.create_session(scan.intrinsics, points_per_frame=250)
        got = list(client.stream(session, scan))
        assert [r.frame_index for r in got] == [0, 1, 2, 3]
        assert len(client.get_map(session)) == got[-1].map_points > 0
        client.close_session(session)


async def test_async_server_name_reaches_a_certificate_naming_another_host(named_tls):
    port, ca_pem = named_tls
    async with AsyncClient(f"127.0.0.1:{port}", root_certificates=ca_pem,
                           server_name="fapc.test") as client:
        assert (await client.server_info()).version
        assert await client.list_sessions() == []
    async with AsyncClient(f"127.0.0.1:{port}", root_certificates=ca_pem, timeout=5) as plain:
        with pytest.raises(ServerUnavailable):
            await plain.server_info()


def test_server_name_needs_tls_and_a_name():
    for make in (Client, AsyncClient):
        with pytest.raises(ValueError, match="server_name: only with TLS"):
            make("127.0.0.1:1", server_name="fapc.test")
        with pytest.raises(ValueError, match="server_name: must be a host name"):
            make("127.0.0.1:1", credentials=grpc.ssl_channel_credentials(), server_name="")
        with pytest.raises(ValueError, match="server_name: must be a host name"):
            make("127.0.0.1:1", credentials=grpc.ssl_channel_credentials(),
                 server_name="fapc test")


@pytest.mark.parametrize("target, warned", [
    ("localhost:50051", False), ("127.0.0.1:50051", False), ("[::1]:50051", False),
    ("unix:/tmp/fapc.sock", False), ("ipv4:127.0.0.1:1,127.0.0.2:2", False),
    ("dns:///localhost:50051", False),
    ("127.example.com:50051", True),  # a host name that starts like an address
    ("10.0.0.1:50051", True), ("ipv4:127.0.0.1:1,10.0.0.1:2", True),
    ("fapc.example:443", True),
])
def test_a_token_without_tls_is_warned_of_unless_it_stays_on_this_machine(target, warned,
                                                                          caplog):
    with caplog.at_level("WARNING", logger="fapc.client"), Client(target, token="t" * 24):
        pass
    assert ("without TLS" in caplog.text) == warned, caplog.text


def test_error_mapping_covers_the_service_codes():
    assert type(error_for(grpc.StatusCode.INVALID_ARGUMENT, "x")) is InvalidFrame
    assert type(error_for(5, "x")) is SessionNotFound  # integer codes inside FrameResult
    assert type(error_for(9, "x")) is PreconditionFailed
    assert type(error_for(grpc.StatusCode.RESOURCE_EXHAUSTED, "x")) is ServerBusy
    too_big = error_for(grpc.StatusCode.RESOURCE_EXHAUSTED,
                        "Received message larger than max (200000 vs. 65536)")
    assert isinstance(too_big, MessageTooLarge) and isinstance(too_big, ServerBusy)
    other = error_for(grpc.StatusCode.INTERNAL, "boom")
    assert type(other) is FapcError and str(other) == "INTERNAL: boom"

    class Fake(grpc.RpcError):
        def code(self):
            return grpc.StatusCode.NOT_FOUND

        def details(self):
            return "session s was closed"

    assert isinstance(from_rpc_error(Fake()), SessionNotFound)


def test_pacer_schedules_frames_on_a_fixed_grid(monkeypatch):
    now = [100.0]
    monkeypatch.setattr("fapc.client.replay.time.perf_counter", lambda: now[0])
    pacer = Pacer(fps=10)
    assert until(pacer.next_due()) == 0.0  # the first frame goes at once
    assert until(pacer.next_due()) == pytest.approx(0.1)
    now[0] += 0.35  # late (frames 2 and 3 were due at +0.2, +0.3): no wait ...
    assert until(pacer.next_due()) == 0.0
    assert until(pacer.next_due()) == 0.0
    assert until(pacer.next_due()) == pytest.approx(0.05)  # ... and the grid is not shifted (+0.4)
    assert pacer.next_due() == pytest.approx(100.5)  # frame 5: start + 5 / fps
    assert until(Pacer(fps=None).next_due()) == 0.0 and Pacer(fps=None).next_due() is None
    for bad in (float("nan"), float("inf")):  # would send unpaced, with no send lag
        with pytest.raises(ValueError, match=rf"fps: must be a finite number .*, got {bad}"):
            Pacer(fps=bad)


def test_send_clock_times_latency_from_the_hand_off_and_lag_from_the_schedule(monkeypatch):
    now = [10.0]
    monkeypatch.setattr("fapc.client.replay.time.perf_counter", lambda: now[0])
    clock = SendClock()
    clock.mark(0, due=9.75)  # handed to gRPC 250 ms after it was due
    clock.mark(1, due=10.5)  # early: no lag (it would have waited)
    clock.mark(2)  # unpaced
    now[0] = 10.5
    assert clock.timing(0) == (pytest.approx(500.0), pytest.approx(250.0))
    assert clock.timing(1) == (pytest.approx(500.0), 0.0)
    assert clock.timing(2) == (pytest.approx(500.0), None)
    assert clock.timing(7) == (None, None)  # unknown (or already answered)


@pytest.mark.parametrize("reconnect", [None, ReconnectPolicy()], ids=["plain", "reconnecting"])
def test_a_paced_stream_says_how_late_each_frame_left(client, scan, reconnect):
    frames = list(scan)
    paced = client.create_session(scan.intrinsics, points_per_frame=200)
    results = list(client.stream(paced, frames, fps=1000, reconnect=reconnect))
    assert [r.frame_index for r in results] == [0, 1, 2, 3]
    assert all(r.send_lag_ms is not None and r.send_lag_ms >= 0 for r in results)
    unpaced = client.create_session(scan.intrinsics, points_per_frame=200)
    results = list(client.stream(unpaced, frames, reconnect=reconnect))
    assert all(r.send_lag_ms is None and r.latency_ms > 0 for r in results)


def _processed_after_a_while(get_session, session) -> int:
    """The session's processed frames a second after its stream ended (20 frames at 10 FPS
    would have reached ~12 by then had the call gone on)."""
    time.sleep(1.0)
    return get_session(session).frames_processed


@pytest.mark.parametrize("reconnect", [ReconnectPolicy(), None], ids=["reconnecting", "plain"])
def test_leaving_the_loop_early_cancels_the_call(client, reconnect):
    """No gc.collect(): the loop held the only reference, so the stream is freed at once
    and its call cancelled; the server stops receiving and processing frames."""
    scan = SyntheticScan(5, num_frames=20, width=W, height=H)
    session = client.create_session(scan.intrinsics, points_per_frame=200)
    for r in client.stream(session, scan, fps=10, reconnect=reconnect):
        if r.frame_index == 1:
            break
    assert _processed_after_a_while(client.get_session, session) <= 4
    assert not client.get_session(session).streaming


def test_closing_a_reconnecting_stream_cancels_its_call(client):
    scan = SyntheticScan(5, num_frames=20, width=W, height=H)
    session = client.create_session(scan.intrinsics, points_per_frame=200)
    with client.stream(session, scan, fps=10) as results:  # held: only close() ends it
        assert next(results).frame_index == 0
    assert _processed_after_a_while(client.get_session, session) <= 3
    assert list(results) == []
    replay = client.replay(scan, fps=10, points_per_frame=200)
    assert next(replay).frame_index == 0
    replay.close()
    assert _processed_after_a_while(client.get_session, replay.session_id) <= 3


async def test_leaving_an_async_loop_early_cancels_the_call(server):
    scan = SyntheticScan(5, num_frames=20, width=W, height=H)
    async with AsyncClient(f"127.0.0.1:{server.port}") as client:
        session = await client.create_session(scan.intrinsics, points_per_frame=200)
        async for r in client.stream(session, scan, fps=10):
            if r.frame_index == 1:
                break
        await asyncio.sleep(1.0)  # the event loop closes the freed stream meanwhile
        info = await client.get_session(session)
        assert info.frames_processed <= 4 and not info.streaming
        await client.close_session(session)


@pytest.mark.parametrize("reconnect", [None, ReconnectPolicy()], ids=["plain", "reconnecting"])
async def test_closing_an_async_client_ends_its_calls_with_cancelled(server, reconnect):
    """A stream and a unary call in progress when the client is closed raise the library's
    Cancelled, not asyncio.CancelledError (which would pass for the task's own
    cancellation: an ``except Exception`` misses it and asyncio takes the task for
    cancelled)."""
    scan = SyntheticScan(5, num_frames=20, width=W, height=H)
    client = AsyncClient(f"127.0.0.1:{server.port}")
    session = await client.create_session(scan.intrinsics, points_per_frame=200)
    results = client.stream(session, scan, fps=10, reconnect=reconnect)
    assert (await anext(results)).frame_index == 0
    asyncio.get_running_loop().call_later(0.2, asyncio.ensure_future, client.close())
    with pytest.raises(Cancelled, match="client was closed"):
        async for _ in results:
            pass
    client = AsyncClient(f"127.0.0.1:{server.port}")
    whole = asyncio.ensure_future(client.get_map(session))
    await asyncio.sleep(0)
    await client.close()
    with pytest.raises(Cancelled, match="client was closed"):
        await whole
    async with AsyncClient(f"127.0.0.1:{server.port}") as other:
        await other.close_session(session)


async def test_calls_on_a_closed_client_raise_cancelled(server):
    """Not gRPC's own errors of its closed channel (a ValueError from the sync one, a
    UsageError from grpc.aio), which no ``except FapcError`` catches."""
    scan = SyntheticScan(5, num_frames=2, width=W, height=H)
    with Client(f"127.0.0.1:{server.port}") as client:
        session = client.create_session(scan.intrinsics, points_per_frame=200)
    calls = [lambda: client.get_session(session), lambda: client.list_sessions(),
             lambda: list(client.stream(session, scan, reconnect=None)),
             lambda: list(client.stream(session, scan))]
    for call in calls:
        with pytest.raises(Cancelled, match=r"the client is closed; no call can start on it"):
            call()
    aclient = AsyncClient(f"127.0.0.1:{server.port}")
    await aclient.close()
    with pytest.raises(Cancelled, match=r"127\.0\.0\.1:\d+: the client is closed"):
        await aclient.get_session(session)
    for reconnect in (None, ReconnectPolicy()):
        with pytest.raises(Cancelled, match="the client is closed"):
            async for _ in aclient.stream(session, scan, reconnect=reconnect):
                pass
    with Client(f"127.0.0.1:{server.port}") as other:
        other.close_session(session)


def test_write_ply_checks_shapes(tmp_path):
    xyz = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="labels must have shape"):
        write_ply(tmp_path / "x.ply", xyz, np.zeros((3, 3), np.uint8), np.zeros(2, np.uint8),
                  np.zeros(3, np.float32))
