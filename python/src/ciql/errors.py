"""Errors as Python exceptions named after the gRPC status, carrying ciqld's message.

Every call of the SDK that ciqld refuses raises a subclass of :class:`CiqlError`; its
``code`` is the gRPC status and ``message`` ciqld's own text, which names the request field
at fault (e.g. ``observations[57]: not a finite number``)."""

from __future__ import annotations

from typing import Final

import grpc


class CiqlError(Exception):
    """ciqld (or the connection to it) refused a call."""

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.message: str = message
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"


class InvalidArgument(CiqlError, ValueError):
    code = grpc.StatusCode.INVALID_ARGUMENT


class NotFound(CiqlError, LookupError):
    code = grpc.StatusCode.NOT_FOUND


class AlreadyExists(CiqlError):
    code = grpc.StatusCode.ALREADY_EXISTS


class FailedPrecondition(CiqlError):
    code = grpc.StatusCode.FAILED_PRECONDITION


class Unauthenticated(CiqlError, PermissionError):
    code = grpc.StatusCode.UNAUTHENTICATED


class PermissionDenied(CiqlError, PermissionError):
    code = grpc.StatusCode.PERMISSION_DENIED


class ResourceExhausted(CiqlError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class OutOfRange(CiqlError):
    code = grpc.StatusCode.OUT_OF_RANGE


class Unavailable(CiqlError, ConnectionError):
    code = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(CiqlError, TimeoutError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(CiqlError):
    code = grpc.StatusCode.CANCELLED


class Aborted(CiqlError):
    code = grpc.StatusCode.ABORTED


class Unimplemented(CiqlError, NotImplementedError):
    code = grpc.StatusCode.UNIMPLEMENTED


class Internal(CiqlError):
    code = grpc.StatusCode.INTERNAL


class DataLoss(CiqlError):
    code = grpc.StatusCode.DATA_LOSS


_BY_CODE: Final[dict[grpc.StatusCode, type[CiqlError]]] = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        NotFound,
        AlreadyExists,
        FailedPrecondition,
        Unauthenticated,
        PermissionDenied,
        ResourceExhausted,
        OutOfRange,
        Unavailable,
        DeadlineExceeded,
        Cancelled,
        Aborted,
        Unimplemented,
        Internal,
        DataLoss,
    )
}


def from_rpc_error(error: grpc.RpcError) -> CiqlError:
    """The exception for a failed call: its class from the status code, ciqld's message."""
    code = error.code() if isinstance(error, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = error.details() if isinstance(error, grpc.Call) else None
    cls = _BY_CODE.get(code, CiqlError)
    if not details:
        details = "the server sent no message"
        if code == grpc.StatusCode.UNIMPLEMENTED:
            details += " (a ciqld older than this SDK lacks the method)"
    return cls(details, code)
