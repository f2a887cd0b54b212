"""Command-line helpers shared by the client commands: how to reach a (secured) server.

:func:`add_connection_arguments` adds ``--token``, ``--token-file``, ``--tls``,
``--tls-ca``, ``--tls-cert``/``--tls-key`` and ``--tls-server-name`` (docs/security.md,
"Command lines"); :func:`connection_options` turns them into the keyword arguments of
``Client`` / ``AsyncClient``. A token comes from ``--token``, ``--token-file`` (its first
line) or ``$FAPC_TOKEN``, the first found.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import grpc

from fapc.client._auth import read_pem
from fapc.client._errors import FapcError

TOKEN_ENV = "FAPC_TOKEN"
_TLS_KEYS = ("credentials", "root_certificates", "certificate_chain")


def add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    """A "connection" group: bearer token and TLS/mTLS flags (see the module docstring)."""
    group = parser.add_argument_group(
        "connection", "credentials for a secured server (docs/security.md)")
    token = group.add_mutually_exclusive_group()
    token.add_argument("--token", metavar="TOKEN",
                       help=f"bearer token (visible in ps: prefer --token-file or ${TOKEN_ENV})")
    token.add_argument("--token-file", metavar="PATH",
                       help=f"file whose first line is the bearer token (default: ${TOKEN_ENV})")
    group.add_argument("--tls", action="store_true",
                       help="TLS, the server verified against the system's root certificates")
    group.add_argument("--tls-ca", metavar="PEM",
                       help="TLS, the server verified against this CA bundle (implies --tls)")
    group.add_argument("--tls-cert", metavar="PEM",
                       help="client certificate chain for mTLS (needs --tls-key; implies --tls)")
    group.add_argument("--tls-key", metavar="PEM",
                       help="private key of --tls-cert (needs --tls-cert)")
    group.add_argument("--tls-server-name", metavar="NAME",
                       help="the name the server's certificate must carry, when --target "
                            "dials another (an IP, a tunnel); needs TLS")


def _token(args: argparse.Namespace) -> str | None:
    if args.token is not None:
        if not args.token.strip():
            raise ValueError("--token: empty")
        return args.token.strip()
    if args.token_file is not None:
        try:
            lines = Path(args.token_file).read_text().splitlines()
        except (OSError, UnicodeDecodeError) as e:
            why = e.strerror if isinstance(e, OSError) else "not text"
            raise ValueError(f"--token-file: cannot read {args.token_file!r}: {why}") from None
        token = lines[0].strip() if lines else ""
        if not token:
            raise ValueError(f"--token-file: {args.token_file!r} has an empty first line")
        return token
    return os.environ.get(TOKEN_ENV, "").strip() or None


def _tls(args: argparse.Namespace) -> dict[str, Any]:
    if (args.tls_cert is None) != (args.tls_key is None):
        given, missing = ("--tls-cert", "--tls-key") if args.tls_key is None else (
            "--tls-key", "--tls-cert")
        raise ValueError(f"{missing}: {given} needs it too (a client certificate is both files)")
    pems = {"root_certificates": read_pem(args.tls_ca, "--tls-ca"),
            "certificate_chain": read_pem(args.tls_cert, "--tls-cert"),
            "private_key": read_pem(args.tls_key, "--tls-key")}
    tls: dict[str, Any] = {k: v for k, v in pems.items() if v is not None}
    if not tls and args.tls:
        tls = {"credentials": grpc.ssl_channel_credentials()}
    if args.tls_server_name is not None:
        tls["server_name"] = _server_name(args.tls_server_name, bool(tls))
    return tls


def _server_name(text: str, tls: bool) -> str:
    if not tls:
        raise ValueError("--tls-server-name: only with TLS (--tls, --tls-ca or --tls-cert)")
    name = text.strip()
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"--tls-server-name: must be a host name, got {text!r}")
    return name


def connection_options(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :class:`Client` / :class:`AsyncClient` from the parsed flags.

    PEM files are read here, once (bytes in the result). Without ``args.target`` (an
    embedded, plaintext server) there are none. Raises ``ValueError`` naming the flag: an
    unreadable or non-PEM file, ``--tls-cert`` without ``--tls-key`` (or the reverse), an
    empty token, ``--tls-server-name`` without TLS, any of the flags without ``--target``.
    """
    if not getattr(args, "target", None):
        if _uses_connection_flags(args):
            raise ValueError("--token/--token-file/--tls*: for --target only (the embedded "
                             "server is plaintext)")
        return {}
    options = _tls(args)
    token = _token(args)
    if token is not None:
        if any(c.isspace() for c in token):
            raise ValueError("--token: must not contain whitespace")
        options["token"] = token
    return options


def describe(options: Mapping[str, Any]) -> dict[str, bool]:
    """What a report may record of the options: TLS, mTLS, a token (never the token)."""
    return {"tls": any(options.get(k) is not None for k in _TLS_KEYS),
            "client_certificate": options.get("certificate_chain") is not None,
            "token": options.get("token") is not None}


def _uses_connection_flags(args: argparse.Namespace) -> bool:
    """Whether any connection flag was given (the environment's token does not count)."""
    return bool(args.token is not None or args.token_file is not None or args.tls
                or args.tls_ca or args.tls_cert or args.tls_key
                or args.tls_server_name is not None)


def parse_size(text: str, flag: str = "--size") -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` -> (width, height), both >= 1; ``ValueError`` naming ``flag``."""
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) < 1 or int(h) < 1:
        raise ValueError(f"{flag} takes WIDTHxHEIGHT, e.g. 320x240, got {text!r}")
    return int(w), int(h)


def explain(error: FapcError, options: Mapping[str, Any]) -> str:
    """The error as one line, with a hint at the flags when it is about credentials."""
    used = describe(options)
    code = error.code
    if code == grpc.StatusCode.UNAUTHENTICATED:
        hint = ("the token was refused" if used["token"] else
                f"no token given (--token, --token-file or ${TOKEN_ENV})")
    elif code == grpc.StatusCode.PERMISSION_DENIED:
        hint = "the credentials are known but not allowed this call"
    elif code == grpc.StatusCode.UNAVAILABLE and not used["tls"]:
        hint = "if the server speaks TLS, give --tls or --tls-ca"
    elif code == grpc.StatusCode.UNAVAILABLE and not used["client_certificate"]:
        hint = ("TLS: check --tls-ca and that the certificate names the --target host (else "
                "--tls-server-name); a server with mTLS also needs --tls-cert and --tls-key")
    elif code == grpc.StatusCode.UNAVAILABLE:
        hint = "TLS: check --tls-ca and that the server trusts the --tls-cert's CA"
    else:
        return str(error)
    return f"{error} ({hint})"
