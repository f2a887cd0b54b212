"""The ``fapc`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module, exposing ``add_arguments(parser)`` and
``run(args) -> int``; a module is imported only when its command runs, so
``fapc --help`` stays fast. This is the composition root of the installed tools:
``demo`` lives in the client package, the others in :mod:`fapc`; the local server that
``fapc demo`` and ``fapc-loadtest --embedded`` start is named here too
(:func:`embedded_server`), so the client package names no server module.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from fapc._malloc import keep_freed_memory

# (command words, module, one-line help)
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("data info", "fapc.data.info", "detect a dataset's format and describe it"),
    ("data synth", "fapc.data.synthetic.cli", "render labelled synthetic scans (ScanNet layout)"),
    ("train", "fapc.train.cli", "train the networks on synthetic scans or ScanNet exports"),
    ("evaluate", "fapc.eval.cli", "evaluate a model on held-out scans (mIoU, ablations)"),
    ("calibrate", "fapc.eval.calibrate", "fit the temperature of a model's confidences on scans"),
    ("demo", "fapc.client.demo", "stream a scan through an embedded server and report"),
    ("view", "fapc.client.follow", "follow a session on a server, live, in Rerun"),
)

EMBEDDED_SERVER = "fapc.server.embedded"  # the local server of fapc demo and fapc-loadtest


def embedded_server(*, mode: str = "thread", **settings: Any) -> Any:
    """A local server, not yet started (``with embedded_server() as server:``, then
    ``server.target``): :class:`fapc.server.embedded.EmbeddedServer` ``(mode=mode)`` of
    :func:`fapc.server.embedded.embedded_config` ``(**settings)``, imported only here."""
    embedded = importlib.import_module(EMBEDDED_SERVER)
    return embedded.EmbeddedServer(embedded.embedded_config(**settings), mode=mode)


def _usage(group: list[str]) -> str:
    """The commands whose first words are ``group`` ([] = all), with their help."""
    shown = [(name, text) for name, _, text in COMMANDS if name.split()[:len(group)] == group]
    width = max(len(name) for name, _ in shown)
    lines = [f"usage: {' '.join(['fapc', '[-v]', *group])} COMMAND [ARGS]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, text in shown]
    lines += ["", "fapc COMMAND --help shows a command's arguments."]
    return "\n".join(lines)


def _group(argv: list[str]) -> list[str]:
    """``argv``'s first word when it names a group of commands ("data"), else []."""
    groups = {name.split()[0] for name, _, _ in COMMANDS if " " in name}
    return argv[:1] if argv[:1] and argv[0] in groups else []


def _match(argv: list[str]) -> tuple[str, str, str, list[str]] | None:
    for name, module, help_text in COMMANDS:
        words = name.split()
        if argv[: len(words)] == words:
            return name, module, help_text, argv[len(words):]
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = False
    while argv and argv[0] in ("-v", "--verbose"):
        verbose, argv = True, argv[1:]
    found = _match(argv)
    if found is None:  # no command, or a group of them ("fapc data --help")
        group = _group(argv)
        print(_usage(group))
        return 0 if argv[len(group):][:1] in (["-h"], ["--help"]) else 2
    name, module_name, help_text, rest = found
    parser = argparse.ArgumentParser(prog=f"fapc {name}", description=help_text)
    module = importlib.import_module(module_name)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    keep_freed_memory()  # the frames' tensors reuse the heap (fapc/_malloc.py)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
