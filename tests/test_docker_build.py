"""The fapc-server image, built and run for real (opt-in: ``FAPC_TEST_DOCKER=1``).

Skipped unless ``FAPC_TEST_DOCKER=1`` and a Docker daemon answers, so CI (which has no
engine) is not slowed. The image is reused when it exists, else built
(``FAPC_TEST_DOCKER_OFFLINE=1``: with docker/build_offline.sh, for machines without
Docker Hub). The drill is docker/smoke.py's: two containers on a shared snapshot volume,
HEALTHCHECK healthy, a reconnecting session, ``docker stop`` of the first mid-scan (a
drain) and the resume on the second.

    FAPC_TEST_DOCKER=1 python -m pytest -q tests/test_docker_build.py
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGE = os.environ.get("FAPC_TEST_DOCKER_IMAGE", "fapc-server:cpu")


def _load_smoke():
    spec = importlib.util.spec_from_file_location("fapc_docker_smoke", ROOT / "docker" / "smoke.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


smoke = _load_smoke()

pytestmark = [
    pytest.mark.skipif(os.environ.get("FAPC_TEST_DOCKER") != "1",
                       reason="opt-in: FAPC_TEST_DOCKER=1 (builds and runs containers)"),
    pytest.mark.skipif(os.environ.get("FAPC_TEST_DOCKER") == "1" and not smoke.daemon_answers(),
                       reason="no Docker daemon answers `docker info`"),
]


@pytest.fixture(scope="module")
def image() -> str:
    smoke.ensure_image(IMAGE, offline=os.environ.get("FAPC_TEST_DOCKER_OFFLINE") == "1")
    return IMAGE


def test_image_runs_as_uid_10001_with_the_health_check_and_sigterm(image):
    fields = "{{.Config.User}}|{{.Config.StopSignal}}|{{json .Config.Healthcheck.Test}}"
    config = smoke.docker("image", "inspect", "-f", fields, image)
    user, stop_signal, health = config.split("|", 2)
    assert user == "fapc" and stop_signal == "SIGTERM"
    assert "/app/docker/healthcheck.py" in health
    uid = smoke.docker("run", "--rm", "--entrypoint", "id", image, "-u")
    assert uid == "10001"


def test_drained_container_hands_its_session_to_a_second_through_the_volume(image):
    report = smoke.drill(image, frames=16, stop_after=5, fps=4.0)
    assert report.indices == tuple(range(16)), "every frame's result once, in order"
    assert report.reconnects == 1 and report.frames_lost == 0
    assert report.exit_code == 0, "the drain ended the server cleanly"
    assert report.drain.signal and report.drain.stopped
    assert report.drain.snapshot_why == "drain"
    assert report.drain.stream_status == "UNAVAILABLE"
    assert "resume" in report.drain.stream_detail
    assert f"{report.session}.snap" in report.snapshot_files
    assert report.resumed_on_second
    assert report.map_points > 0 and report.maps_equal, (report.map_points,
                                                         report.reference_points)
