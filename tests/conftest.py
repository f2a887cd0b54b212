"""Fixtures shared by the service tests."""

from __future__ import annotations

import pytest

from fapc.server.app import load_model
from fapc.server.config import ModelSettings


@pytest.fixture(scope="module")
def model():
    """The untrained light network: real computation, no dependency on shipped weights."""
    return load_model(ModelSettings(weights="untrained"))[0]
