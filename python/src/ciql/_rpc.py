"""The channel to ciqld and the one place calls are made: the bearer token on every call,
and every gRPC failure turned into the :mod:`ciql.errors` exception of its status."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import grpc

from .errors import from_rpc_error

T = TypeVar("T")

# Larger than any message ciqld sends or accepts by default (its --max-message-bytes).
_MAX_MESSAGE = 64 * 1024 * 1024


def channel(addr: str, ca_cert: str | Path | None) -> grpc.Channel:
    """A channel to ``addr``: ``host:port`` or ``http://host:port`` in the clear,
    ``https://host:port`` over TLS trusting ``ca_cert`` (a PEM file; default: the system's
    roots). Passing ``ca_cert`` to a bare ``host:port`` also selects TLS."""
    options = [
        ("grpc.max_receive_message_length", _MAX_MESSAGE),
        ("grpc.max_send_message_length", _MAX_MESSAGE),
    ]
    tls = ca_cert is not None
    for scheme in ("http://", "https://"):
        if addr.startswith(scheme):
            addr = addr[len(scheme) :]
            tls = tls or scheme == "https://"
    addr = addr.rstrip("/")
    if not addr or ":" not in addr:
        raise ValueError(f"addr: {addr!r} is not HOST:PORT (e.g. 127.0.0.1:50051)")
    if not tls:
        return grpc.insecure_channel(addr, options=options)
    roots = Path(ca_cert).read_bytes() if ca_cert is not None else None
    return grpc.secure_channel(addr, grpc.ssl_channel_credentials(roots), options=options)


class Rpc:
    """Calls one channel with the token's metadata and maps errors."""

    def __init__(self, chan: grpc.Channel, token: str | None, timeout_s: float | None) -> None:
        self.channel = chan
        self.metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        self.timeout_s = timeout_s

    def unary(self, method: Callable[..., T], request: object, deadline: bool = True) -> T:
        """One call; ``deadline=False`` for calls as long as their work (an upload, an
        evaluation), which have none."""
        try:
            return method(request, metadata=self.metadata, timeout=self.timeout_s if deadline else None)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None

    def stream(self, method: Callable[..., Iterator[T]], request: object) -> Iterator[T]:
        """A server stream (no deadline): its messages, then the end; an error mid-stream
        raises."""
        try:
            for message in method(request, metadata=self.metadata):
                yield message
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
