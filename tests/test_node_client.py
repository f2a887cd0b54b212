"""The contract from a second language: tests/node/client.mjs, a Node.js client that loads
proto/ with @grpc/proto-loader (no Python, no generated code), against a real server.

It needs node and the packages of tests/node/package-lock.json (``npm ci`` in tests/node,
which .ci/run does). Without them the test is skipped, saying so, except under CI
(``CI=true``), where it fails: there the second-language client must run.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
from pathlib import Path

import pytest
from _servers import serving

NODE_DIR = Path(__file__).resolve().parent / "node"
PACKAGES = ("@grpc/grpc-js", "@grpc/proto-loader")


def _node_or_skip() -> str:
    node = shutil.which("node")
    missing = [] if node else ["node (Node.js >= 18)"]
    modules = NODE_DIR / "node_modules"
    missing += [p for p in PACKAGES if not (modules / p / "package.json").exists()]
    if not missing:
        return node
    why = f"missing {', '.join(missing)}: run `npm ci` in {NODE_DIR} (Node.js >= 18)"
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI must run the Node.js client: {why}")
    pytest.skip(why)


async def test_a_nodejs_client_built_from_the_proto_files_alone(model):
    node = _node_or_skip()
    async with serving(model) as s:
        proc = await asyncio.create_subprocess_exec(
            node, str(NODE_DIR / "client.mjs"), f"127.0.0.1:{s.port}",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        out, err = await asyncio.wait_for(proc.communicate(), 300)
    assert proc.returncode == 0, err.decode()
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert summary["results"] == 5 and summary["map_points"] > 0 and summary["chunks"] > 1
