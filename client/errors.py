"""Typed exceptions of the client, each carrying the service's error code.

``AeroromError.code`` is one of :data:`aerorom_client.protocol.ERROR_CODES`;
``details`` holds the reply's extra fields (``seq``, ``expected_seq``,
``inputs``, ...). :func:`error_from_reply` picks the class for a code.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "AeroromError",
    "ServiceError",
    "ProtocolViolation",
    "UnknownRomError",
    "UnknownSessionError",
    "OptionRejected",
    "CapacityError",
    "SequenceError",
    "InputRejected",
    "OutOfBoxRejected",
    "ShuttingDownError",
    "NotRecordingError",
    "StepTimeout",
    "NoServiceError",
    "SessionLost",
    "error_from_reply",
]


class AeroromError(Exception):
    """Base of every client error: ``code`` (str), ``message``, ``details`` (dict)."""

    code = "internal"

    def __init__(self, message: str, code: str | None = None, **details: Any):
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.details = details

    def __str__(self) -> str:
        return f"[{self.code}] {self.message}"


class ServiceError(AeroromError):
    """The service answered with an error (the base of the ones below; also ``internal``)."""


class ProtocolViolation(ServiceError):
    """``bad_message``, ``unsupported_version``, ``too_large``, ``unknown_op``: the request broke the protocol."""


class UnknownRomError(ServiceError):
    code = "unknown_rom"


class UnknownSessionError(ServiceError):
    code = "unknown_session"


class OptionRejected(ServiceError):
    code = "bad_option"


class CapacityError(ServiceError):
    code = "too_many_sessions"


class SequenceError(ServiceError):
    """``seq_gap``, ``stale_seq``, ``seq_conflict``; ``expected_seq`` is the one the service waits for."""

    @property
    def expected_seq(self) -> int | None:
        return self.details.get("expected_seq")


class InputRejected(ServiceError, ValueError):
    """``bad_input``: NaN/Inf or a wrong count of conditions or modes; the session's state is unchanged."""

    code = "bad_input"


class OutOfBoxRejected(InputRejected):
    """``out_of_box`` under the ``error`` policy; ``inputs`` names the inputs outside the box."""

    code = "out_of_box"

    @property
    def inputs(self) -> list[str]:
        return list(self.details.get("inputs", []))


class ShuttingDownError(ServiceError):
    code = "shutting_down"


class NotRecordingError(ServiceError):
    """``not_recording``: the instance cannot write its log; nothing was applied (another instance may serve)."""

    code = "not_recording"


class StepTimeout(AeroromError, TimeoutError):
    """No reply in time, after retrying the same ``seq``; the step may or may not have been applied."""

    code = "timeout"


class NoServiceError(AeroromError, ConnectionError):
    code = "no_service"


class SessionLost(AeroromError, ConnectionError):
    """The session is gone on the service side (instance stopped, session freed); ``reason`` says why."""

    code = "session_lost"

    @property
    def reason(self) -> str | None:
        return self.details.get("reason")


_BY_CODE: dict[str, type[AeroromError]] = {
    "bad_message": ProtocolViolation,
    "unsupported_version": ProtocolViolation,
    "too_large": ProtocolViolation,
    "unknown_op": ProtocolViolation,
    "unknown_rom": UnknownRomError,
    "unknown_session": UnknownSessionError,
    "bad_option": OptionRejected,
    "too_many_sessions": CapacityError,
    "seq_gap": SequenceError,
    "stale_seq": SequenceError,
    "seq_conflict": SequenceError,
    "bad_input": InputRejected,
    "out_of_box": OutOfBoxRejected,
    "shutting_down": ShuttingDownError,
    "not_recording": NotRecordingError,
    "internal": ServiceError,
    "timeout": StepTimeout,
    "no_service": NoServiceError,
    "session_lost": SessionLost,
}


def error_from_reply(msg: dict) -> AeroromError:
    """The typed exception for an error reply ``{"v", "error", "message", ...}``."""
    code = str(msg.get("error", "internal"))
    details = {k: v for k, v in msg.items() if k not in ("v", "error", "message")}
    cls = _BY_CODE.get(code, ServiceError)
    return cls(str(msg.get("message", code)), code=code, **details)
