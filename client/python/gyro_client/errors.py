"""Errors of the gyroscope services as Python exceptions.

Every failure the servers report (a gRPC status on a unary or streaming call, or an in-band
``SessionResponse.error`` on the simulator's pipelined Session stream) is raised as a
:class:`GyroError` subclass chosen by its status code, carrying the code (``grpc.StatusCode``) and
the server's message, so callers can ``except gyro_client.NotFound`` or inspect ``err.code``.
Bad input caught on the client before anything is sent raises plain :class:`ValueError` instead.
"""

from __future__ import annotations

from typing import Dict, Optional, Type

import grpc

__all__ = [
    "GyroError",
    "Cancelled",
    "Unknown",
    "InvalidArgument",
    "DeadlineExceeded",
    "NotFound",
    "AlreadyExists",
    "PermissionDenied",
    "ResourceExhausted",
    "FailedPrecondition",
    "Aborted",
    "OutOfRange",
    "Unimplemented",
    "Internal",
    "Unavailable",
    "DataLoss",
    "Unauthenticated",
    "error_for",
    "from_rpc_error",
]


class GyroError(Exception):
    """A failure reported by a gyroscope server (or the transport to it).

    Attributes:
        code: the gRPC status code (``grpc.StatusCode``).
        message: the server's message (``details()`` of the status), unchanged.
        context: what the client was doing (``"sim 127.0.0.1:50051 Step"``), or None.
    """

    #: The status code a subclass stands for (None on the base class).
    CODE: Optional[grpc.StatusCode] = None

    def __init__(self, code: grpc.StatusCode, message: str, context: Optional[str] = None):
        self.code = code
        self.message = message
        self.context = context
        where = f"{context}: " if context else ""
        super().__init__(f"{where}{code.name}: {message}")


def _subclass(name: str, code: grpc.StatusCode, doc: str) -> Type[GyroError]:
    return type(name, (GyroError,), {"CODE": code, "__doc__": doc, "__module__": __name__})


Cancelled = _subclass("Cancelled", grpc.StatusCode.CANCELLED, "The call was cancelled.")
Unknown = _subclass("Unknown", grpc.StatusCode.UNKNOWN, "An error of no known kind.")
InvalidArgument = _subclass(
    "InvalidArgument",
    grpc.StatusCode.INVALID_ARGUMENT,
    "The server refused the request's content (a config, a shape, a non-finite value, a spec).",
)
DeadlineExceeded = _subclass(
    "DeadlineExceeded", grpc.StatusCode.DEADLINE_EXCEEDED, "The call ran past its deadline."
)
NotFound = _subclass(
    "NotFound", grpc.StatusCode.NOT_FOUND, "An unknown (or closed) batch, run or sweep."
)
AlreadyExists = _subclass("AlreadyExists", grpc.StatusCode.ALREADY_EXISTS, "It exists already.")
PermissionDenied = _subclass(
    "PermissionDenied", grpc.StatusCode.PERMISSION_DENIED, "The caller may not do that."
)
ResourceExhausted = _subclass(
    "ResourceExhausted",
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    "A server limit (instances, batches, message size) was reached.",
)
FailedPrecondition = _subclass(
    "FailedPrecondition",
    grpc.StatusCode.FAILED_PRECONDITION,
    "The target is not in a state for that (e.g. a run that is not running).",
)
Aborted = _subclass("Aborted", grpc.StatusCode.ABORTED, "The operation was aborted.")
OutOfRange = _subclass("OutOfRange", grpc.StatusCode.OUT_OF_RANGE, "A value out of range.")
Unimplemented = _subclass(
    "Unimplemented", grpc.StatusCode.UNIMPLEMENTED, "The server does not serve that method."
)
Internal = _subclass("Internal", grpc.StatusCode.INTERNAL, "A server bug or storage failure.")
Unavailable = _subclass(
    "Unavailable",
    grpc.StatusCode.UNAVAILABLE,
    "The server cannot be reached, went away mid-call, or is shutting down.",
)
DataLoss = _subclass("DataLoss", grpc.StatusCode.DATA_LOSS, "Unrecoverable data loss.")
Unauthenticated = _subclass(
    "Unauthenticated",
    grpc.StatusCode.UNAUTHENTICATED,
    "The call needs the server's token (`authorization: Bearer TOKEN`) and had none or another.",
)

_BY_CODE: Dict[grpc.StatusCode, Type[GyroError]] = {
    cls.CODE: cls
    for cls in (
        Cancelled,
        Unknown,
        InvalidArgument,
        DeadlineExceeded,
        NotFound,
        AlreadyExists,
        PermissionDenied,
        ResourceExhausted,
        FailedPrecondition,
        Aborted,
        OutOfRange,
        Unimplemented,
        Internal,
        Unavailable,
        DataLoss,
        Unauthenticated,
    )
}
# google.rpc.Code numbers (what SessionResponse.error.code carries) to grpc.StatusCode.
_BY_NUMBER: Dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def error_for(code, message: str, context: Optional[str] = None) -> GyroError:
    """The exception for a status: ``code`` is a ``grpc.StatusCode`` or its number (3, 5, ...)."""
    if not isinstance(code, grpc.StatusCode):
        code = _BY_NUMBER.get(int(code), grpc.StatusCode.UNKNOWN)
    cls = _BY_CODE.get(code, GyroError)
    return cls(code, message, context)


def from_rpc_error(err: grpc.RpcError, context: Optional[str] = None) -> GyroError:
    """The exception for a failed gRPC call (``grpc.RpcError`` with ``code()``/``details()``)."""
    code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
    details = err.details() if hasattr(err, "details") else str(err)
    return error_for(code or grpc.StatusCode.UNKNOWN, details or "", context)
