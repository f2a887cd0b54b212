"""``fapc-server``: run the FAPC gRPC service (examples: :data:`EXAMPLES`).

The settings and the server are imported after the flags are parsed: ``--help`` is
plain text and fast (no torch).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import sys
from collections.abc import Sequence

log = logging.getLogger("fapc.server")

EXAMPLES = """examples:
  fapc-server --port 50051 --metrics-port 9464
  fapc-server --config server.yaml --set limits.max_sessions=8
  FAPC_LIMITS_IDLE_TIMEOUT_S=60 fapc-server
"""

# named flags -> dotted settings (the rest through --set)
_FLAGS = {
    "host": "host", "port": "port", "workers": "workers.workers",
    "torch_threads": "workers.torch_threads", "weights": "model.weights",
    "device": "model.device", "runtime": "model.runtime", "metrics_port": "metrics.port",
    "log_level": "log_level",
    "log_format": "log_format", "max_sessions": "limits.max_sessions",
    "idle_timeout": "limits.idle_timeout_s", "grace": "grace_s",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fapc-server", description="Run the FAPC gRPC service (docs/service.md).",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML file of settings (sections as in ServerConfig)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any setting, e.g. limits.max_message_bytes=8388608 (repeatable)")
    p.add_argument("--host", help="listen address (default [::])")
    p.add_argument("--port", type=int, help="gRPC port (default 50051; 0 = free port)")
    p.add_argument("--workers", type=int, help="sessions stepped in parallel (0 = cores)")
    p.add_argument("--torch-threads", type=int, help="torch threads (0 = cores // workers)")
    p.add_argument("--weights", help="weights file, or 'untrained' (default: shipped weights)")
    p.add_argument("--device", help="auto, cpu, cuda, cuda:N")
    p.add_argument("--runtime", help="the 2D encoder's: auto, torch, onnxruntime, openvino")
    p.add_argument("--metrics-port", type=int, help="Prometheus port (-1 = off)")
    p.add_argument("--max-sessions", type=int)
    p.add_argument("--idle-timeout", type=float, help="seconds before an idle session closes")
    p.add_argument("--grace", type=float, help="shutdown grace period, seconds")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING, ERROR")
    p.add_argument("--log-format", choices=("json", "text"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0 after a drain; 2 when the settings are refused (nothing was started);
    1 when the start failed on what they point at (files, ports, store, weights, device).
    Either failure is one line on stderr naming the setting."""
    args = build_parser().parse_args(argv)
    from fapc.server.config_load import load_config, parse_overrides, unknown_env
    from fapc.server.logs import setup_logging

    try:
        overrides = parse_overrides(args.set)
        overrides.update({key: getattr(args, flag) for flag, key in _FLAGS.items()
                          if getattr(args, flag) is not None})
        config = load_config(args.config, overrides=overrides)
    except (OSError, ValueError) as e:
        print(f"fapc-server: {e}", file=sys.stderr)
        return 2
    setup_logging(config.log_level, config.log_format)
    for name, closest in unknown_env(os.environ).items():
        log.warning("environment variable %s is not a setting; ignored%s", name,
                    f" (did you mean {closest}?)" if closest else "",
                    extra={"variable": name})
    from fapc._malloc import keep_freed_memory
    from fapc.server.app import serve  # torch and the model after the flags
    from fapc.server.errors import StartupError

    keep_freed_memory()  # the frames' tensors reuse the heap (fapc/_malloc.py)

    try:
        with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C during the drain
            asyncio.run(serve(config))
    except StartupError as e:  # a file, a port, the snapshot store, the weights, the device
        log.error("cannot start: %s", e)
        print(f"fapc-server: cannot start: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
