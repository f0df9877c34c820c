"""The one exception type a request is refused with."""

from __future__ import annotations

from rnrdp_client.protocol import ERROR_CODES, error_body


class ApiError(Exception):
    """A request refused with an HTTP-style status and a stable error code."""

    def __init__(self, code: str, message: str, status: int | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = status if status is not None else ERROR_CODES[code][0]

    def body(self) -> dict:
        return error_body(self.code, self.message, self.status)
