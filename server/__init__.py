"""The FAPC gRPC service (grpc.aio): one stateful session per scan.

    from fapc.server import ServerConfig, create_server
    server, port = await create_server(ServerConfig(port=0))
    ...
    await server.stop()

``fapc-server`` (:mod:`fapc.server.__main__`) runs one from YAML, ``FAPC_*`` environment
variables and flags (:func:`load_config`). Names are imported on first use, so reading
the config (and ``fapc-server --help``) does not load torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FapcServer": "fapc.server.app",
    "create_server": "fapc.server.app",
    "load_model": "fapc.server.app",
    "serve": "fapc.server.app",
    "LimitsConfig": "fapc.server.config",
    "MetricsConfig": "fapc.server.config",
    "ModelSettings": "fapc.server.config",
    "ServerConfig": "fapc.server.config",
    "WorkersConfig": "fapc.server.config",
    "load_config": "fapc.server.config_load",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'fapc.server' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
