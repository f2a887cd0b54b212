"""Fixtures shared by the tests: the untrained model and a real Redis."""

from __future__ import annotations

import os
import shutil
import subprocess
import time

import pytest
from _replicas import free_port

from fapc.server.app import load_model
from fapc.server.config import ModelSettings
from fapc.server.snapshot_redis import RedisStore


@pytest.fixture(scope="module")
def model():
    """The untrained light network: real computation, no dependency on shipped weights."""
    return load_model(ModelSettings(weights="untrained"))[0]


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory):
    """A real Redis: ``FAPC_TEST_REDIS_URL`` (what .ci/run starts), else a private
    redis-server on a free port when the binary is installed; skipped only outside CI."""
    url = os.environ.get("FAPC_TEST_REDIS_URL")
    if url:
        yield url
        return
    binary = shutil.which("redis-server")
    if binary is None:
        if os.environ.get("CI") == "true":
            pytest.fail("CI=true but no Redis: set FAPC_TEST_REDIS_URL or install redis-server")
        pytest.skip("no Redis here: set FAPC_TEST_REDIS_URL or install redis-server "
                    "(apt-get install redis-server); CI runs these")
    port, folder = free_port(), tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen([binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no", "--dir", str(folder)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"redis://127.0.0.1:{port}/0"
    store = RedisStore(url, timeout_s=1.0)
    deadline = time.monotonic() + 20
    while True:
        try:
            store.ping()
            break
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                proc.kill()
                pytest.fail(f"redis-server on port {port} did not start")
            time.sleep(0.1)
    yield url
    proc.terminate()
    proc.wait(10)
