"""The one exception type a request is refused with, and the refusal of a bad body."""

from __future__ import annotations

from rnrdp_client.protocol import ERROR_CODES, error_body
from rnrdp_client.wire import NestingError, WireError


class ApiError(Exception):
    """A request refused with an HTTP-style status and a stable error code."""

    def __init__(self, code: str, message: str, status: int | None = None, moved_to: str | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = status if status is not None else ERROR_CODES[code][0]
        self.moved_to = moved_to  # session_moved: the replica that holds the session now

    def body(self) -> dict:
        return error_body(self.code, self.message, self.status, self.moved_to)


def body_error(e: WireError) -> ApiError:
    """The refusal of an undecodable body: 422 ``invalid_request`` for one nested too deep
    (well-formed, but more than the API takes), 400 ``malformed_body`` for the rest."""
    if isinstance(e, NestingError):
        return ApiError("invalid_request", str(e))
    return ApiError("malformed_body", str(e))
