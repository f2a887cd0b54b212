"""The FAPC gRPC service (grpc.aio): one stateful session per scan.

    from fapc.server import ServerConfig, create_server
    server, port = await create_server(ServerConfig(port=0))
    ...
    await server.stop()

``fapc-server`` (:mod:`fapc.server.__main__`) runs one from YAML, ``FAPC_*`` environment
variables and flags (:func:`load_config`).
"""

from fapc.server.app import FapcServer, create_server, load_model, serve
from fapc.server.config import (
    LimitsConfig,
    MetricsConfig,
    ModelSettings,
    SegmenterDefaults,
    ServerConfig,
    WorkersConfig,
    load_config,
)

__all__ = [
    "FapcServer",
    "LimitsConfig",
    "MetricsConfig",
    "ModelSettings",
    "SegmenterDefaults",
    "ServerConfig",
    "WorkersConfig",
    "create_server",
    "load_config",
    "load_model",
    "serve",
]
