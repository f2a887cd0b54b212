"""Authentication and per-principal limits: a ``grpc.aio.ServerInterceptor``.

Every call of ``fapc.v1.SegmentationService`` is authenticated (health and reflection are
not: probes and ``grpcurl describe`` carry no token) from

- ``authorization: Bearer <token>`` metadata, whose sha256 is looked up in the principals
  file, or
- a verified client certificate (mTLS): its common name, mapped through the principals
  file's ``cert_names`` or, with ``auth.cert_principals``, taken as the principal itself.

A call without either ends ``UNAUTHENTICATED``. The handler then runs with the
:class:`Principal` in a context variable (:func:`current_principal`), which the servicer
uses to stamp new sessions with their owner and to hide other principals' sessions
(``NOT_FOUND``, exactly as for an unknown id, so ids cannot be probed). The interceptor
itself enforces the request size and the frame rate of each principal; the session count
is checked where sessions are created. A limit that is hit ends the call
``RESOURCE_EXHAUSTED`` with a message naming it.

Principals file (YAML)::

    principals:
      alice:
        token_sha256: [9f86d081884c7d65...]   # printf %s "$TOKEN" | sha256sum
        cert_names: [alice-laptop]           # client certificate common names
        max_sessions: 4                      # optional: overrides of auth.* defaults
        max_fps: 30
        max_message_bytes: 4194304
"""

from __future__ import annotations

import contextvars
import hashlib
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import grpc

from fapc.config import read_yaml
from fapc.server.config import AuthConfig
from fapc.server.guards import RequestGate

log = logging.getLogger(__name__)

_PRINCIPAL: contextvars.ContextVar[Principal | None] = contextvars.ContextVar(
    "fapc_principal", default=None)
_LIMIT_KEYS = ("max_sessions", "max_fps", "max_message_bytes")


@dataclass(frozen=True)
class Principal:
    """Who a call is from, and what that principal may ask (0 = no per-principal limit)."""

    name: str
    max_sessions: int = 0
    max_fps: float = 0.0
    max_message_bytes: int = 0


def current_principal() -> Principal | None:
    """The principal of the call being handled; ``None`` when authentication is off."""
    return _PRINCIPAL.get()


def hash_token(token: str) -> str:
    """The hex sha256 of a bearer token, as the principals file stores it."""
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class Principals:
    """The principals of a server: token hashes and certificate names -> :class:`Principal`."""

    by_token_hash: Mapping[str, Principal]
    by_cert_name: Mapping[str, Principal]
    cert_principals: bool  # an unmapped verified certificate's CN is a principal itself
    defaults: Principal  # limits of principals named only by certificate
    names: frozenset[str] = frozenset()  # of the file's principals

    def from_token(self, token: str) -> Principal | None:
        return self.by_token_hash.get(hash_token(token))

    def from_cert(self, common_name: str) -> Principal | None:
        if common_name in self.by_cert_name:
            return self.by_cert_name[common_name]
        if common_name in self.names:  # its certificates are its cert_names, not its name
            log.warning("a client certificate's common name %r is the name of a principal "
                        "of the principals file but not one of its cert_names: refused",
                        common_name)
            return None
        if self.cert_principals:
            return Principal(common_name, self.defaults.max_sessions, self.defaults.max_fps,
                             self.defaults.max_message_bytes)
        return None


def _principal(name: str, entry: Mapping[str, Any], defaults: AuthConfig, where: str
               ) -> Principal:
    unknown = set(entry) - {"token_sha256", "cert_names", *_LIMIT_KEYS}
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} of principal {name!r}")
    limits = {key: entry.get(key, getattr(defaults, key)) for key in _LIMIT_KEYS}
    for key, value in limits.items():  # bool is an int; NaN passes "< 0"
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or not math.isfinite(value) or value < 0):
            raise ValueError(f"{where}: principals.{name}.{key} must be a finite number "
                             f">= 0, got {value!r}")
    return Principal(name, int(limits["max_sessions"]), float(limits["max_fps"]),
                     int(limits["max_message_bytes"]))


def _names(entry: Mapping[str, Any], key: str, name: str, where: str) -> list[str]:
    value = entry.get(key, [])
    value = [value] if isinstance(value, str) else value
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ValueError(f"{where}: principals.{name}.{key} must be a list of strings")
    return value


def parse_principals(data: Any, config: AuthConfig, where: str = "principals") -> Principals:
    """A principals mapping (the YAML file's content) -> :class:`Principals`;
    ``ValueError`` naming the bad entry."""
    if not isinstance(data, Mapping) or not isinstance(data.get("principals", {}), Mapping):
        raise ValueError(f"{where}: expected a mapping 'principals: {{name: {{...}}}}'")
    tokens: dict[str, Principal] = {}
    certs: dict[str, Principal] = {}
    for name, entry in (data.get("principals") or {}).items():
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: principals.{name} must be a mapping")
        principal = _principal(str(name), entry, config, where)
        for digest in _names(entry, "token_sha256", name, where):
            digest = digest.lower()
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError(f"{where}: principals.{name}.token_sha256: {digest[:12]}... "
                                 "is not a hex sha256")
            if digest in tokens:
                raise ValueError(f"{where}: a token of {name!r} is also {tokens[digest].name!r}'s")
            tokens[digest] = principal
        for cn in _names(entry, "cert_names", name, where):
            certs[cn] = principal
    defaults = Principal("", config.max_sessions, config.max_fps, config.max_message_bytes)
    names = frozenset(str(name) for name in data.get("principals") or {})
    return Principals(tokens, certs, config.cert_principals, defaults, names)


def load_principals(config: AuthConfig) -> Principals:
    """The principals of ``config`` (its YAML file, if any); ``ValueError`` naming
    ``auth.principals_file`` when the file cannot be read, is not YAML or is malformed."""
    if not config.principals_file:
        return parse_principals({}, config)
    where = f"auth.principals_file {config.principals_file!r}"
    return parse_principals(read_yaml(config.principals_file, where) or {}, config, where)


class RateBuckets:
    """One token bucket per principal: ``rate`` frames/s, at most ``rate * burst_s`` at once."""

    def __init__(self, burst_s: float, clock: Callable[[], float] = time.monotonic):
        self.burst_s = burst_s
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # name -> (tokens, at)

    def take(self, name: str, rate: float) -> bool:
        """Spend one frame of ``name``'s budget; ``False`` when it is exhausted."""
        if rate <= 0:
            return True
        now = self.clock()
        capacity = max(1.0, rate * self.burst_s)
        tokens, at = self._buckets.get(name, (capacity, now))
        tokens = min(capacity, tokens + (now - at) * rate)
        if tokens < 1.0:
            self._buckets[name] = (tokens, now)
            return False
        self._buckets[name] = (tokens - 1.0, now)
        return True


def authenticate(context: grpc.aio.ServicerContext, principals: Principals) -> Principal | None:
    """The caller of ``context``: bearer token first (``Bearer``, any case, then one or more
    spaces: RFC 6750; spaces around the token ignored), then a verified client certificate.
    ``ValueError`` saying why for a request with several ``authorization`` headers: which
    one counts would be a proxy's or library's choice, so none does."""
    values = [str(v) for key, v in context.invocation_metadata() or () if key == "authorization"]
    if len(values) > 1:
        raise ValueError(f"authorization: {len(values)} headers in one request; send one "
                         "'Bearer <token>'")
    if values:
        scheme, _, token = values[0].partition(" ")
        if scheme.lower() == "bearer" and token.strip():
            return principals.from_token(token.strip())
        return None
    auth = context.auth_context() or {}
    for cn in auth.get("x509_common_name", ()):
        principal = principals.from_cert(cn.decode(errors="replace"))
        if principal is not None:
            return principal
    return None


class AuthInterceptor(RequestGate):
    """Authenticates SegmentationService calls and applies per-principal limits."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED  # a limit hit

    def __init__(self, principals: Principals, burst_s: float):
        self.principals = principals
        self.rates = RateBuckets(burst_s)

    async def begin(self, context: grpc.aio.ServicerContext, method: str) -> Principal:
        """Authenticate (or end the call UNAUTHENTICATED) and set the call's principal."""
        why = "authorization: a known 'Bearer <token>' or client certificate is required"
        try:
            principal = authenticate(context, self.principals)
        except ValueError as e:
            principal, why = None, str(e)
        if principal is None:
            log.info("unauthenticated call", extra={"method": method, "peer": context.peer(),
                                                    "detail": why})
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, why)
        _PRINCIPAL.set(principal)
        return principal

    def refusal(self, principal: Principal, request: Any, method: str, number: int | None
                ) -> str | None:
        """A request over the principal's size limit; a stream's frame over its rate."""
        limit = principal.max_message_bytes
        if limit and request.ByteSize() > limit:
            return f"max_message_bytes: a request of {request.ByteSize()} bytes is over " \
                   f"principal {principal.name!r}'s limit of {limit} bytes"
        if number is not None and not self.rates.take(principal.name, principal.max_fps):
            return f"max_fps: principal {principal.name!r} sent frames faster than " \
                   f"{principal.max_fps:g}/s over its streams (burst " \
                   f"{self.rates.burst_s:g} s); slow down"
        return None


def server_interceptors(config: AuthConfig) -> list[grpc.aio.ServerInterceptor]:
    """The interceptors ``config`` asks for (none when authentication is off)."""
    if not config.enabled:
        return []
    return [AuthInterceptor(load_principals(config), config.burst_s)]
