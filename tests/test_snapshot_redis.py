"""The Redis store's check of its own setup, against real redis-servers started here.

A Redis that can lose the ownership records (no persistence, or eviction when full) makes
every replica drop the sessions it serves, and one whose largest value is smaller than a
session the limits allow stops snapshotting that session; the server says so when it
starts, and a snapshot over the limit is refused by name, the previous one kept.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from _redis import redis_binary, start_redis
from _servers import make_config, new_session, request, serving, stream

from fapc.data.synthetic import SyntheticScan
from fapc.server import create_server
from fapc.server.config import SnapshotConfig
from fapc.server.errors import SnapshotStoreError
from fapc.server.snapshot_redis import RedisStore, redis_setup
from fapc.server.snapshots import StoreSetup, decode_snapshot

LOST = "snapshot store can lose sessions"


@pytest.fixture()
def binary():
    found = redis_binary()
    if found is None:
        pytest.skip("no redis-server here; CI runs this")
    return found


def started(binary, folder, *args: str):
    proc, url = start_redis(binary, folder, args=args)
    return proc, RedisStore(url, timeout_s=2.0)


def stop(proc) -> None:
    proc.terminate()
    proc.wait()


@pytest.mark.parametrize("args, found", [
    ((), ["persistence is off"]),
    (("--appendonly", "yes"), []),
    (("--save", "900 1"), []),
    (("--appendonly", "yes", "--maxmemory", "10mb", "--maxmemory-policy", "allkeys-lru"),
     ["maxmemory-policy is allkeys-lru"]),
    (("--maxmemory", "10mb", "--maxmemory-policy", "volatile-ttl"),
     ["persistence is off", "maxmemory-policy is volatile-ttl"]),
    (("--appendonly", "yes", "--maxmemory", "10mb", "--maxmemory-policy", "noeviction"), []),
    (("--appendonly", "yes", "--maxmemory-policy", "allkeys-lru"), []),  # no maxmemory: no eviction
])
def test_the_store_names_each_way_its_redis_can_lose_records(binary, tmp_path, args, found):
    proc, store = started(binary, tmp_path, *args)
    try:
        problems = store.setup().problems
    finally:
        stop(proc)
    assert len(problems) == len(found)
    for problem, start in zip(problems, found, strict=True):
        assert problem.startswith(start)


def test_a_redis_that_hides_its_configuration_is_taken_as_it_is(binary, tmp_path, caplog):
    """Managed services rename or refuse CONFIG: nothing can be told, and nothing fails."""
    proc, store = started(binary, tmp_path, "--rename-command", "CONFIG", "")
    try:
        with caplog.at_level(logging.INFO, logger="fapc.server.snapshot_redis"):
            assert store.setup() == StoreSetup()
        store.ping()  # the store itself still works
    finally:
        stop(proc)
    assert "cannot read its configuration" in caplog.text


def test_the_check_reads_what_config_get_answers():
    assert redis_setup({"appendonly": "no", "save": " "}).problems[0].startswith("persistence")
    assert redis_setup({"appendonly": "no", "save": "3600 1"}).problems == ()
    assert redis_setup({"appendonly": "yes", "save": "", "maxmemory": "0",
                        "maxmemory-policy": "allkeys-random"}).problems == ()
    assert redis_setup({"proto-max-bulk-len": "536870912"}).max_blob_bytes == 2**29
    assert redis_setup({}).max_blob_bytes is None


@pytest.mark.parametrize("args, warned", [((), True), (("--appendonly", "yes"), False)])
async def test_a_server_on_a_redis_without_persistence_warns_at_start(binary, tmp_path, model,
                                                                     caplog, args, warned):
    proc, store = started(binary, tmp_path, *args)
    config = replace(make_config(), snapshots=SnapshotConfig(store="redis", redis_url=store.url))
    try:
        with caplog.at_level(logging.WARNING, logger="fapc.server.resume"):
            server, _ = await create_server(config, model=model, model_name="untrained")
            await server.stop(0)
    finally:
        stop(proc)
    found = [r for r in caplog.records if r.getMessage().startswith(LOST)]
    assert len(found) == int(warned)
    if warned:
        assert "persistence is off" in found[0].getMessage()
        assert found[0].store == store.describe()


def test_the_kubernetes_redis_keeps_the_records_across_a_restart(binary, tmp_path):
    """docker/k8s/redis.yaml's own settings: a Redis container restarted in its pod (the
    emptyDir kept) comes back with the ownership records, and the server has nothing to
    warn about."""
    manifest = Path(__file__).parents[1] / "docker" / "k8s" / "redis.yaml"
    deployment = next(doc for doc in yaml.safe_load_all(manifest.read_text())
                      if doc["kind"] == "Deployment")
    args = deployment["spec"]["template"]["spec"]["containers"][0]["args"]
    proc, store = started(binary, tmp_path, *args)
    try:
        assert store.setup().problems == ()
        assert store.claim("a" * 24) == 1
    finally:
        stop(proc)  # SIGTERM: what the kubelet sends
    proc, store = started(binary, tmp_path, *args)  # the same folder, as the emptyDir
    try:
        assert store.current("a" * 24) == 1
        assert store.claim("a" * 24) == 2
    finally:
        stop(proc)


MB = 1 << 20  # the smallest proto-max-bulk-len Redis accepts


def test_a_blob_over_the_largest_value_is_refused_by_name_and_the_last_one_kept(binary,
                                                                               tmp_path):
    """Sent, it would make Redis drop the connection ("Connection reset by peer")."""
    proc, store = started(binary, tmp_path, "--proto-max-bulk-len", "1mb")
    sid = "b" * 24
    try:
        assert store.setup().max_blob_bytes == MB
        epoch = store.claim(sid)
        store.put(sid, b"small", epoch)
        with pytest.raises(SnapshotStoreError, match=f"proto-max-bulk-len {MB}") as e:
            store.put(sid, bytes(MB + 1), epoch)
        assert f"{MB + 1} bytes" in str(e.value) and sid in str(e.value)
        assert store.get(sid) == b"small"
        store.put(sid, bytes(MB), epoch)  # at the limit: taken
        assert len(store.get(sid)) == MB
    finally:
        stop(proc)


@pytest.mark.parametrize("max_points, warned", [(5_000_000, True), (2_000, False)])
async def test_a_server_warns_when_its_sessions_can_outgrow_the_largest_value(
        binary, tmp_path, model, caplog, max_points, warned):
    proc, store = started(binary, tmp_path, "--appendonly", "yes", "--proto-max-bulk-len", "1mb")
    config = replace(make_config(max_points_per_session=max_points),
                     snapshots=SnapshotConfig(store="redis", redis_url=store.url))
    try:
        with caplog.at_level(logging.WARNING, logger="fapc.server.sessions"):
            server, _ = await create_server(config, model=model, model_name="untrained")
            row = server.servicer.sessions.point_row_bytes
            await server.stop(0)
    finally:
        stop(proc)
    found = [r for r in caplog.records if "snapshot can outgrow" in r.getMessage()]
    assert len(found) == int(warned)
    if warned:
        assert found[0].points_at_most == MB // row and found[0].proto_max_bulk_len == MB
        assert found[0].max_points_per_session == max_points


async def test_a_session_past_the_largest_value_goes_on_and_keeps_its_last_snapshot(
        binary, tmp_path, model, caplog):
    proc, store = started(binary, tmp_path, "--appendonly", "yes", "--proto-max-bulk-len", "1mb")
    prefix = "fapc:test-bulk:"
    config = replace(make_config(), snapshots=SnapshotConfig(
        store="redis", redis_url=store.url, redis_prefix=prefix, every_frames=1))
    scan = SyntheticScan(4, num_frames=6, width=160, height=120)
    try:
        async with serving(model, config) as s:
            sid = await new_session(s.stub, scan, points_per_frame=2048)
            with caplog.at_level(logging.ERROR, logger="fapc.server.resume"):
                results, error = await stream(s.stub, sid, [request(f, sid) for f in scan])
            assert error is None and [r.index for r in results] == list(range(6))
            row = s.server.servicer.sessions.point_row_bytes
            assert results[-1].map_points * row > MB  # the map outgrew the limit
            marks = [r.snapshot_index for r in results if r.HasField("snapshot_index")]
            assert marks and marks[-1] < 5  # written while it fit, then no more
            registry = s.server.servicer.metrics.registry
            counts = {result: registry.get_sample_value(
                "fapc_snapshots_total", {"why": "periodic", "result": result}) or 0
                for result in ("written", "failed")}
            assert counts["written"] == len(set(marks)) and counts["failed"] >= 1
        failed = [r for r in caplog.records if r.getMessage() == "snapshot failed"]
        assert len(failed) == counts["failed"]
        assert all(f"proto-max-bulk-len {MB}" in r.error for r in failed)
        blob = RedisStore(store.url, prefix=prefix).get(sid)
        assert blob is not None and len(blob) <= MB
        assert decode_snapshot(blob, "redis").last_index == marks[-1]
    finally:
        stop(proc)
