"""Fixtures shared by the tests: the untrained model and a real Redis."""

from __future__ import annotations

import os

import pytest
from _redis import redis_binary, start_redis

from fapc.server.app import load_model
from fapc.server.config import ModelSettings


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
    binary = redis_binary()
    if binary is None:
        pytest.skip("no Redis here: set FAPC_TEST_REDIS_URL or install redis-server "
                    "(apt-get install redis-server); CI runs these")
    proc, url = start_redis(binary, tmp_path_factory.mktemp("redis"))
    yield url
    proc.terminate()
    proc.wait(10)
