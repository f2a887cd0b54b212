"""The installed package exposes every folder of the source tree under its import name."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _package_folders() -> set[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    names = set()
    for top, folder in config["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            names.add(".".join([top, *rel.parts]))
    return names


def test_every_package_folder_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = _package_folders()
    assert {"fapc", "fapc.gltree", "fapc.server", "fapc.client"} <= found  # the walk finds them
    assert found <= set(config["packages"]) | {"fapc.server", "fapc.client"}


def test_import_names_resolve_to_their_folders():
    for name, folder in [("fapc", "fapc"), ("fapc.server", "server"), ("fapc.client", "client")]:
        module = importlib.import_module(name)
        assert Path(module.__file__).resolve().parent == (ROOT / folder).resolve()


def test_method_package_never_imports_the_service():
    code = (
        "import sys, fapc, fapc.data, fapc.geometry;"
        "bad = [m for m in sys.modules if m.startswith(('fapc.server', 'fapc.client'))];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_lists_commands():
    out = subprocess.run(
        [sys.executable, "-m", "fapc.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "data synth" in out and "demo" in out


def test_a_group_of_commands_has_its_own_help():
    """``fapc data --help`` printed the top-level usage and exited 2."""
    def fapc(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "fapc.cli", *argv], capture_output=True,
                              text=True)

    shown = fapc("data", "--help")
    assert shown.returncode == 0, shown.stdout
    assert shown.stdout.startswith("usage: fapc [-v] data COMMAND")
    assert "data info" in shown.stdout and "data synth" in shown.stdout
    assert "train" not in shown.stdout and "demo" not in shown.stdout
    missing = fapc("data")  # a group alone is not a command
    assert missing.returncode == 2 and missing.stdout == shown.stdout


def test_the_readme_library_snippet_runs_and_names_real_fields(tmp_path):
    """It named ``ids`` and ``timings``; the fields are ``point_ids`` and ``timings_ms``."""
    import re

    from fapc.data.synthetic import write_dataset

    text = (ROOT / "README.md").read_text()
    snippet = next(block for block in re.findall(r"```python\n(.*?)```", text, re.S)
                   if "OnlineSegmenter" in block)
    scene = write_dataset(tmp_path, scenes=1, frames=2, width=80, height=60, seed=3)[0]
    assert '"scans/scene0000_00"' in snippet
    scope: dict = {}
    exec(snippet.replace('"scans/scene0000_00"', repr(str(scene))), scope)
    comment = next(line for line in snippet.splitlines() if "seg.step(" in line).split("#")[1]
    names = re.findall(r"\b[a-z_]+\b", comment)
    assert names and all(hasattr(scope["out"], name) for name in names), names
