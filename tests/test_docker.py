"""docker/: the health probe against a real server, and the deployment files' invariants.

No Docker engine runs on this project's machines, so the images are not built here; these
tests hold what can be checked without one: the probe the images run answers for real,
and the compose file, Kubernetes manifests and proxy configuration agree with each other
and with the server's defaults.
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fapc.server import MetricsConfig, ServerConfig, WorkersConfig, create_server

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
PROBE = DOCKER / "healthcheck.py"


def _probe(port: int) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(PROBE), "--target", f"127.0.0.1:{port}", "--timeout", "5"],
        capture_output=True, text=True, timeout=60,
    )


async def test_probe_reports_serving_then_fails_once_the_server_is_gone(model):
    config = ServerConfig(
        host="127.0.0.1", port=0, grace_s=0.5, metrics=MetricsConfig(port=-1),
        workers=WorkersConfig(workers=1, torch_threads=1),
    )
    server, port = await create_server(config, model=model)
    try:
        ok = await asyncio.to_thread(_probe, port)
    finally:
        await server.stop()
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == "SERVING"
    gone = _probe(port)
    assert gone.returncode == 1
    assert "unhealthy" in gone.stderr


def _k8s_docs() -> list[dict]:
    docs = []
    for path in sorted((DOCKER / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d and "metadata" in d]
    return docs


def _upstream_block(conf: str) -> str:
    match = re.search(r"upstream fapc \{(.*?)\}", conf, re.S)
    assert match, "no 'upstream fapc' block"
    return match.group(1)


def test_statefulset_probes_and_ports_match_the_server_defaults():
    defaults = ServerConfig()
    docs = {(d["kind"], d["metadata"]["name"]): d for d in _k8s_docs()}
    sts = docs[("StatefulSet", "fapc")]
    pod = sts["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"grpc": defaults.port, "metrics": defaults.metrics.port}
    assert container["readinessProbe"]["grpc"]["port"] == defaults.port
    assert container["livenessProbe"]["grpc"]["port"] == defaults.port
    grace = next(e["value"] for e in container["env"] if e["name"] == "FAPC_GRACE_S")
    assert pod["terminationGracePeriodSeconds"] > float(grace), "drain must fit the pod grace"
    assert sts["spec"]["serviceName"] == "fapc-headless"
    assert ("Service", "fapc-headless") in docs and ("PodDisruptionBudget", "fapc") in docs


def test_proxies_hash_the_session_header_over_every_replica():
    docs = {(d["kind"], d["metadata"]["name"]): d for d in _k8s_docs()}
    replicas = docs[("StatefulSet", "fapc")]["spec"]["replicas"]
    k8s_conf = docs[("ConfigMap", "fapc-proxy")]["data"]["nginx.conf"]
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    replica_services = sorted(s for s in compose["services"] if s.startswith("fapc-"))
    for conf, servers in [
        (k8s_conf, [f"fapc-{i}.fapc-headless:50051" for i in range(replicas)]),
        ((DOCKER / "nginx.conf").read_text(), [f"{s}:50051" for s in replica_services]),
    ]:
        block = _upstream_block(conf)
        assert "hash $http_x_fapc_session consistent;" in block
        assert re.findall(r"server (\S+)", block) == servers
        assert "grpc_pass grpc://fapc;" in conf
    assert len(replica_services) == 3
    assert set(compose["services"]["proxy"]["depends_on"]) == set(replica_services)


@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.cuda"])
def test_images_run_as_non_root_with_a_grpc_health_check(name):
    text = (DOCKER / name).read_text()
    assert re.search(r"^USER fapc$", text, re.M)
    assert "HEALTHCHECK" in text and "docker/healthcheck.py" in text
    assert "torch==2.13.0" in text
    assert text.count("FROM ") >= 2, "multi-stage"
    assert re.search(r'^ENTRYPOINT \["fapc-server"\]$', text, re.M)
