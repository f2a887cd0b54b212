"""Server behaviour over time: vanished clients, idle expiry, backlogs, drain, health,
reflection and metrics — all through a real server on port 0."""

from __future__ import annotations

import asyncio
import gc
import os
import subprocess
import sys
import time
import urllib.request
import weakref
from dataclasses import replace

import grpc
import pytest
from _servers import (
    HEADER,
    WorkersHeld,
    actor_held,
    make_config,
    new_session,
    request,
    serving,
    stream,
)
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from fapc.data.synthetic import SyntheticScan
from fapc.server import MetricsConfig, WorkersConfig
from fapc.v1 import service_pb2 as pb

SERVICE = "fapc.v1.SegmentationService"


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(3, num_frames=6, width=80, height=60)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


async def wait_for(predicate, timeout=20.0, what="condition"):
    """Poll an async predicate (not a timing assertion: only a bound on a hang)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if await predicate():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


async def health_status(channel, service=""):
    stub = health_pb2_grpc.HealthStub(channel)
    return (await stub.Check(health_pb2.HealthCheckRequest(service=service))).status


VANISHING_CLIENT = """
import sys
from fapc.client import Client
from fapc.data.synthetic import SyntheticScan
frames = SyntheticScan(3, num_frames=40, width=80, height=60)
with Client(sys.argv[1]) as client:
    for result in client.stream(sys.argv[2], frames, fps=5):
        print("result", result.frame_index, flush=True)
"""


async def test_vanished_client_leaves_server_healthy_and_session_until_idle_timeout(
        model, scan, frames):
    async with serving(model, make_config(idle_timeout_s=3.0)) as s:
        sid = await new_session(s.stub, scan)
        client = subprocess.Popen(
            [sys.executable, "-c", VANISHING_CLIENT, f"127.0.0.1:{s.port}", sid],
            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            line = await asyncio.to_thread(client.stdout.readline)
            assert line.startswith("result 0"), line
            client.kill()  # SIGKILL mid-stream: no goodbye
            await asyncio.to_thread(client.wait)
        finally:
            client.kill()
            client.stdout.close()
        session = s.server.servicer.sessions.get(sid)

        async def detached():
            return session.stream is None
        await wait_for(detached, what="the server to notice the vanished client")
        assert await health_status(s.channel) == health_pb2.HealthCheckResponse.SERVING
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.frames_processed >= 1 and not info.streaming
        # reachable: a new client resumes and continues after the last fused frame.
        # ResumeSession, not GetSession's counters: a frame still in a worker when the
        # client vanished is fused after that, and a re-send of it is refused
        resumed = await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert resumed.last_frame_index >= info.last_frame_index
        nxt = replace(frames[0], index=resumed.last_frame_index + 1)
        results, error = await stream(s.stub, sid, [request(nxt, sid)])
        assert error is None and results[0].status == pb.FRAME_STATUS_PROCESSED

        async def expired():
            try:
                await s.stub.GetSession(pb.SessionRef(session_id=sid))
            except grpc.aio.AioRpcError as e:
                assert e.code() == grpc.StatusCode.NOT_FOUND and "idle" in e.details()
                return True
            return False
        await wait_for(expired, what="the idle timeout")


async def test_idle_timeout_releases_the_memory(model, scan, frames):
    async with serving(model, make_config(idle_timeout_s=1.0)) as s:
        sid = await new_session(s.stub, scan)
        ref = weakref.ref(s.server.servicer.sessions.get(sid).segmenter)
        results, _ = await stream(s.stub, sid, [request(frames[0], sid)])
        assert results[0].map_points > 0

        async def gone():
            return not (await s.stub.ListSessions(pb.ListSessionsRequest())).sessions
        await wait_for(gone, what="the idle timeout")
        gc.collect()
        assert ref() is None, "the expired session's segmenter is still referenced"
        info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())
        assert info.load.sessions == 0 and info.load.map_points == 0
        results, error = await stream(s.stub, sid, [request(frames[1], sid)])
        assert error.code() == grpc.StatusCode.NOT_FOUND and "idle timeout" in error.details()


async def test_a_session_busy_with_a_frame_is_not_idle(model, scan):
    async with serving(model, make_config(idle_timeout_s=0.2)) as s:
        sid = await new_session(s.stub, scan)
        session = s.server.servicer.sessions.get(sid)
        async with actor_held(session):  # what a long frame step holds
            await asyncio.sleep(0.5)
            assert await s.server.servicer.expire_idle() == 0
            assert session.segmenter is not None

        async def gone():
            return session.segmenter is None
        await wait_for(gone, what="the idle timeout once the step is over")


async def test_latest_backlog_replaces_frames_not_started(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, backlog="latest")
        session = s.server.servicer.sessions.get(sid)
        async with actor_held(session):  # no frame can start: frames pile up
            call = s.stub.StreamFrames(iter([request(f, sid) for f in frames]),
                                       metadata=((HEADER, sid),))

            async def all_read():
                return session.waiting() == len(frames)
            await wait_for(all_read, what="the reader to take every frame")
            assert session.queued() == 1  # the newest; the others will be DROPPED
        results = [r async for r in call]
        assert [r.index for r in results] == list(range(len(frames)))
        dropped = [r.index for r in results if r.status == pb.FRAME_STATUS_DROPPED]
        processed = [r.index for r in results if r.status == pb.FRAME_STATUS_PROCESSED]
        assert len(dropped) >= len(frames) - 2 and processed[-1] == len(frames) - 1
        assert results[-1].frames_dropped == len(dropped) == session.frames_dropped
        assert all(r.num_points == 0 for r in results if r.status == pb.FRAME_STATUS_DROPPED)


async def test_latest_steps_the_newest_frame_once_a_worker_is_free(model, scan, frames):
    """With the one worker stepping another session's frame, a latest session's frames
    wait in its mailbox, replaceable (each replaced one answered DROPPED at once): the one
    stepped when the worker frees is the newest. Before, its first frame was handed to the
    pool's queue at once and stepped, stale, after the others."""
    config = replace(make_config(), workers=WorkersConfig(workers=1, torch_threads=1))
    async with serving(model, config) as s:
        busy = await new_session(s.stub, scan)
        live = await new_session(s.stub, scan, backlog="latest")
        held = WorkersHeld(s.server.servicer)
        other = asyncio.ensure_future(stream(s.stub, busy, [request(frames[0], busy)]))

        async def stepping():
            info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())
            return info.load.busy_workers == 1
        await wait_for(stepping, what="the other session's step")
        call = s.stub.StreamFrames(iter([request(f, live) for f in frames[:5]]),
                                   metadata=((HEADER, live),))
        session = s.server.servicer.sessions.get(live)

        async def replaced():  # answered DROPPED while the newest waits for the worker
            return session.frames_dropped == 4
        await wait_for(replaced, what="four frames to be replaced")
        assert session.queued() == 1
        held.release()
        results = [r async for r in call]
        assert (await other)[1] is None
    assert [pb.FrameStatus.Name(r.status)[13:] for r in results] == [
        "DROPPED", "DROPPED", "DROPPED", "DROPPED", "PROCESSED"]


async def test_all_backlog_is_bounded_and_loses_nothing(model, scan, frames):
    async with serving(model, make_config(max_queued_frames=2)) as s:
        sid = await new_session(s.stub, scan)
        session = s.server.servicer.sessions.get(sid)

        async def queued() -> int:
            return (await s.stub.GetServerInfo(pb.GetServerInfoRequest())).load.queued_frames
        async with actor_held(session):
            call = s.stub.StreamFrames(iter([request(f, sid) for f in frames]),
                                       metadata=((HEADER, sid),))

            async def full():
                return await queued() == 2
            await wait_for(full, what="the queue to fill")
            await asyncio.sleep(0.3)  # the reader keeps trying; the queue must not grow
            assert await queued() == 2
        results = [r async for r in call]
        assert [r.index for r in results] == list(range(len(frames)))
        assert all(r.status == pb.FRAME_STATUS_PROCESSED for r in results)


async def test_health_and_reflection_list_the_service(model):
    async with serving(model) as s:
        assert await health_status(s.channel) == health_pb2.HealthCheckResponse.SERVING
        info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())  # before any session
        assert (info.model, info.serving, info.load.sessions) == ("untrained", True, 0)
        assert info.workers == 2 and info.torch_threads == 1 and info.version
        assert await health_status(s.channel, SERVICE) == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(s.channel)
        requests = [reflection_pb2.ServerReflectionRequest(list_services=""),
                    reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE)]
        answers = [a async for a in stub.ServerReflectionInfo(iter(requests))]
        names = {x.name for x in answers[0].list_services_response.service}
        assert {SERVICE, "grpc.health.v1.Health",
                "grpc.reflection.v1alpha.ServerReflection"} <= names
        files = answers[1].file_descriptor_response.file_descriptor_proto
        assert files and b"fapc/v1/service.proto" in files[0]


async def test_drain_reports_not_serving_and_ends_streams_after_their_frame(model, scan,
                                                                             frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        watch = health_pb2_grpc.HealthStub(s.channel).Watch(
            health_pb2.HealthCheckRequest(service=SERVICE))
        assert (await watch.read()).status == health_pb2.HealthCheckResponse.SERVING
        gate = asyncio.Event()

        async def frames_then_wait():
            for f in frames[:2]:
                yield request(f, sid)
            await gate.wait()

        call = s.stub.StreamFrames(frames_then_wait(), metadata=((HEADER, sid),))
        first = await call.read()
        stopping = asyncio.create_task(s.server.stop(grace=5.0))
        assert (await watch.read()).status == health_pb2.HealthCheckResponse.NOT_SERVING
        results = [first]
        with pytest.raises(grpc.aio.AioRpcError) as e:
            while (r := await call.read()) != grpc.aio.EOF:
                results.append(r)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in e.value.details()
        session = s.server.servicer.sessions.get(sid)
        # every frame the server fused was answered before the stream ended
        assert session.last_index == results[-1].index
        assert [r.index for r in results] == list(range(len(results)))
        gate.set()
        watch.cancel()  # an open Watch would hold the stop for its whole grace period
        await stopping


async def test_metrics_endpoint_counts_frames_stages_sessions_and_errors(model, scan, frames):
    config = replace(make_config(), metrics=MetricsConfig(host="127.0.0.1", port=0))
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
        await stream(s.stub, "nope", [request(frames[1], "nope")])
        url = f"http://127.0.0.1:{s.server.metrics_port}/metrics"
        text = await asyncio.to_thread(lambda: urllib.request.urlopen(url).read().decode())
    assert 'fapc_frames_total{status="processed"} 1.0' in text
    assert 'fapc_stage_seconds_count{stage="encoder2d"} 1.0' in text
    assert "fapc_sessions 1.0" in text
    assert 'fapc_errors_total{code="NOT_FOUND",method="StreamFrames"} 1.0' in text
    assert "fapc_map_points " in text
