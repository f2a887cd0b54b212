"""How both clients reach their server: every connection option, in one place.

:class:`Connection` is the constructor that :class:`~fapc.client.Client` and
:class:`~fapc.client.AsyncClient` share: it turns their keyword arguments (message size,
TLS PEMs or credentials, the name TLS checks, metadata, a bearer token) into a ``grpc`` or
``grpc.aio`` channel, its stub and every call's metadata. A new connection option is one
keyword there.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import ModuleType
from typing import Any, ClassVar

import grpc

from fapc.client._auth import PemLike, call_metadata, channel_credentials
from fapc.client._calls import Unary
from fapc.client._errors import Cancelled
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import SESSION_HEADER

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
DEFAULT_TIMEOUT_S = 30.0  # deadline of unary calls

Metadata = tuple[tuple[str, str], ...]


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, Any]]:
    """Message size and keepalive options of every client channel (one place).

    Keepalive pings every 30 s (even on an idle stream) detect a dead server or a
    dropped NAT mapping within ~40 s; the server permits pings this often.
    """
    return [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
    ]


def server_name_options(server_name: str | None, tls: bool) -> list[tuple[str, str]]:
    """Options making TLS check the server's certificate for ``server_name`` (and send it
    as the calls' ``:authority``) whichever address the target dials; ``[]`` for ``None``.

    ``ValueError`` naming ``server_name`` without TLS or for an empty or spaced name.
    """
    if server_name is None:
        return []
    if not tls:
        raise ValueError("server_name: only with TLS (root_certificates, a client "
                         "certificate or credentials)")
    if not server_name or any(c.isspace() for c in server_name):
        raise ValueError(f"server_name: must be a host name without whitespace, "
                         f"got {server_name!r}")
    return [("grpc.ssl_target_name_override", server_name),
            ("grpc.default_authority", server_name)]


class Connection:
    """The constructor both clients share: the channel (of the subclass's ``transport``),
    the stub and every call's metadata. Arguments: :class:`fapc.client.Client`."""

    transport: ClassVar[ModuleType]  # grpc (Client) or grpc.aio (AsyncClient)

    def __init__(
        self,
        target: str,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        credentials: grpc.ChannelCredentials | None = None,
        metadata: Sequence[tuple[str, str]] = (),
        token: str | None = None,
        root_certificates: PemLike | None = None,
        certificate_chain: PemLike | None = None,
        private_key: PemLike | None = None,
        server_name: str | None = None,
    ):
        creds = channel_credentials(credentials, root_certificates, certificate_chain,
                                    private_key)
        tls = creds is not None
        options = channel_options(max_message_bytes) + server_name_options(server_name, tls)
        self._metadata = call_metadata(metadata, token, tls, target)  # the token among it
        self._channel = (self.transport.insecure_channel(target, options=options) if not tls
                         else self.transport.secure_channel(target, creds, options=options))
        self._stub = pb_grpc.SegmentationServiceStub(self._channel)
        self.target = target
        self.timeout = timeout
        self.max_message_bytes = max_message_bytes
        self.server_name = server_name
        self._closed = False  # set by close(): no call may start after it

    def _start(self, call: Unary) -> Any:
        """``call`` started on this channel: grpc's answer (a grpc.aio awaitable, a stream
        of chunks for :attr:`Unary.chunks`)."""
        method = getattr(self._stub, call.method)
        return method(call.request, timeout=call.timeout or self.timeout,
                      metadata=self._metadata_for(call.sid))

    def _start_stream(self, sid: str, timeout: float | None, requests: Any) -> Any:
        """A ``StreamFrames`` call of session ``sid`` sending ``requests``."""
        return self._stub.StreamFrames(requests, timeout=timeout,
                                       metadata=self._metadata_for(sid))

    def _start_watch(self, request: Any, timeout: float | None) -> Any:
        """A ``WatchSession`` call of ``request`` (a ``WatchRequest``)."""
        return self._stub.WatchSession(request, timeout=timeout,
                                       metadata=self._metadata_for(request.session_id))

    def _metadata_for(self, sid: str = "") -> Metadata:
        """Every call's metadata, plus the session header a proxy routes on (``sid``);
        :class:`Cancelled` once the client is closed (every call starts here: gRPC's own
        error would be a ValueError or a UsageError of its closed channel)."""
        if self._closed:
            raise Cancelled(f"{self.target}: the client is closed; no call can start on it",
                            grpc.StatusCode.CANCELLED)
        return self._metadata + (((SESSION_HEADER, sid),) if sid else ())
