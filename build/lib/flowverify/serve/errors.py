"""The service's one error type: an HTTP status, a short code and a message for the caller.

Every error response has the body ``{"error": CODE, "message": TEXT}``.
"""

from __future__ import annotations


class ApiError(Exception):
    """A request the service refuses: ``status`` (4xx, or 503), ``code``, ``message``."""

    def __init__(self, status: int, code: str, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message
        self.headers = headers or {}

    def body(self) -> dict:
        return {"error": self.code, "message": self.message}
