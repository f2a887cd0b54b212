"""Generate Python code for proto/fapc/v1/*.proto into fapc/v1/ (committed).

proto/grpc/health/v1/health.proto is shipped for clients in other languages only: its
Python code comes with grpcio-health-checking, so nothing is generated from it.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def fapc_protos() -> list[Path]:
    """The .proto files of the contract, ``proto/fapc/**`` (not the shipped health proto)."""
    return sorted((ROOT / "proto" / "fapc").rglob("*.proto"))


def generate(out_root: Path) -> None:
    """Write ``fapc/v1/*_pb2.py``, ``*_pb2_grpc.py`` and ``*.pyi`` under ``out_root``."""
    import grpc_tools
    from grpc_tools import protoc

    protos = sorted(str(p.relative_to(ROOT / "proto")) for p in fapc_protos())
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "protoc",
        f"-I{ROOT / 'proto'}",
        f"-I{include}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--grpc_python_out={out_root}",
        *protos,
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed")


if __name__ == "__main__":
    generate(ROOT)
    sys.exit(0)
