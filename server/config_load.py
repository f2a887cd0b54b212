"""Reading the server's configuration: one typed object from YAML, environment and flags.

Precedence, lowest first: the dataclass defaults, a YAML file (``--config``), the
environment (``FAPC_<SECTION>_<FIELD>``, e.g. ``FAPC_LIMITS_MAX_SESSIONS=8``; top-level
fields as ``FAPC_<FIELD>``, e.g. ``FAPC_PORT``), then ``--set section.field=value``
flags and the named flags of ``fapc-server``. Unknown keys are errors, not ignored. The
sections and their rules are :mod:`fapc.server.config`; the loader is :mod:`fapc.config`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fapc import config as settings
from fapc.config import read_yaml
from fapc.server.config import ServerConfig

ENV_PREFIX = "FAPC_"
# FAPC_* variables that are no server setting but other programs' of the project: the
# client CLIs' token (client/_cli.py), compose's image and port choices (docker/compose.yaml),
# docker/healthcheck.py's TLS flags, the tests' switches (tests/, .ci/run)
OTHER_ENV = ("FAPC_TOKEN", "FAPC_IMAGE", "FAPC_PYTHON_IMAGE", "FAPC_PROXY_IMAGE",
             "FAPC_PROXY_PORT", "FAPC_HEALTHCHECK_", "FAPC_TEST_")
RENAMED = {"segmenter.label_render": "segmenter.render"}  # the names before SegmenterConfig


def env_settings(env: Mapping[str, str]) -> dict[str, str]:
    """``FAPC_*`` variables -> dotted keys (``FAPC_LIMITS_MAX_SESSIONS`` -> limits.max_sessions)."""
    found = settings.env_settings(ServerConfig, env, ENV_PREFIX)
    old = {ENV_PREFIX + k.replace(".", "_").upper(): v for k, v in RENAMED.items()}
    return found | {v: settings.Text(env[k]) for k, v in old.items() if k in env}


def unknown_env(env: Mapping[str, str]) -> dict[str, str | None]:
    """``FAPC_*`` variables that are no setting (nor another program's, ``OTHER_ENV``) ->
    the closest setting's variable, or ``None``. Not errors: the prefix is shared."""
    old = {ENV_PREFIX + k.replace(".", "_").upper() for k in RENAMED}
    return {k: v for k, v in settings.unknown_env(ServerConfig, env, ENV_PREFIX,
                                                  OTHER_ENV).items() if k not in old}


def parse_overrides(items: Sequence[str]) -> dict[str, str]:
    """``["limits.max_sessions=8", ...]`` -> dotted keys; ``ValueError`` on a bad item."""
    return settings.parse_sets(items)


def load_config(path: str | Path | None = None, *, env: Mapping[str, str] | None = None,
                overrides: Mapping[str, Any] | None = None) -> ServerConfig:
    """Defaults <- YAML file <- ``FAPC_*`` environment <- dotted ``overrides`` (text values
    are read as their setting's type).

    The sources are merged first and checked once, so a rule that ties two settings holds
    for the result, whichever source gave each (``auth.cert_principals`` in the file,
    ``FAPC_TLS_CLIENT_CA_FILE`` from the environment).
    """
    data: Any = {}
    if path is not None:
        data = read_yaml(path, f"--config {path}") or {}
        if not isinstance(data, Mapping):
            raise ValueError(f"--config {path}: the config file must be a mapping of settings")
    given = {k: settings.Text(v) if isinstance(v, str) else v
             for k, v in (overrides or {}).items()}
    data = settings.merge(data, settings.nest(env_settings(os.environ if env is None else env)))
    data = settings.merge(data, settings.nest(given))
    return settings.load(ServerConfig, _renamed(data))


def _renamed(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """``data`` with the settings of :data:`RENAMED` under their names now."""
    seg = data.get("segmenter")
    if not isinstance(seg, Mapping) or "label_render" not in seg:
        return data
    if "render" in seg:
        raise ValueError("segmenter.label_render is the old name of segmenter.render: give "
                         "one of them")
    seg = {("render" if k == "label_render" else k): v for k, v in seg.items()}
    return {**data, "segmenter": seg}
