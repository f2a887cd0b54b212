"""Fail when the committed protobuf code differs from what proto/ generates.

Run by .ci/run. Regenerates into a temporary folder with grpcio-tools and compares
file by file with fapc/v1/.
"""

from __future__ import annotations

import filecmp
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    sys.path.insert(0, str(ROOT / "scripts"))
    from gen_proto import fapc_protos, generate

    protos = fapc_protos()  # proto/grpc/health/v1 is grpcio-health-checking's to generate
    if not protos:
        print("no .proto files yet: nothing to check")
        return 0

    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        fresh = Path(tmp) / "fapc" / "v1"
        committed = ROOT / "fapc" / "v1"
        stale = [
            p.name
            for p in sorted(fresh.iterdir())
            if not (committed / p.name).exists() or not filecmp.cmp(p, committed / p.name, False)
        ]
    if stale:
        print("generated code is stale, run `python scripts/gen_proto.py`:", ", ".join(stale))
        return 1
    print(f"generated code matches {len(protos)} proto file(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
