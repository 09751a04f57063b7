"""The service's options and limits, declared once.

``ServeSettings`` travels to every uvicorn worker as JSON in ``$FLOWVERIFY_SERVE_SETTINGS``
(workers are separate processes started by uvicorn); unknown keys are an error.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields

from flowverify.detect import DEFAULT_WEIGHTS
from flowverify.errors import InputError
from flowverify.match.runtime import check as check_runtime
from flowverify.verify.config import VerifyConfig
from flowverify.verify.registry import matcher_spec

SETTINGS_ENV = "FLOWVERIFY_SERVE_SETTINGS"
API_KEY_ENV = "FLOWVERIFY_API_KEY"  # one key, or several separated by commas


@dataclass(frozen=True)
class ServeSettings:
    """Options of ``flowverify serve``; the limits bound memory and latency per worker."""

    objects: str  # template list (OBJECTS.json) loaded at start, read-only through the API
    store: str | None = None  # directory of objects enrolled through the API; None: enrolment off
    matcher: str = "flowmatchnet"  # a name of flowverify.verify.registry.MATCHERS
    # VerifyConfig.to_dict() of VerifyConfig.resolve(--config, ...); {}: the matcher's shipped one
    verify_config: dict = field(default_factory=dict)
    weights: str = DEFAULT_WEIGHTS  # detector weights (name or file)
    threads: int | None = None  # torch threads per worker; None: torch's default
    queue_size: int = 16  # requests admitted per worker (running + waiting); more get 503
    max_body_bytes: int = 20 * 1024 * 1024
    max_pixels: int = 25_000_000  # per decoded image (checked from the header, before decoding)
    max_photos: int = 16  # photos per enrolled object
    max_boxes: int = 100  # boxes per /v1/verify request
    max_top_k: int = 100
    default_top_k: int = 10
    api_keys: tuple[str, ...] = ()  # empty: no authentication
    runtime: str | None = None  # where the networks run (flowverify.match.runtime; None: default)

    def __post_init__(self) -> None:
        positive = ("queue_size", "max_body_bytes", "max_pixels", "max_photos", "max_boxes")
        for name in (*positive, "max_top_k", "default_top_k"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise InputError(f"serve setting {name} must be a positive integer")
        if self.default_top_k > self.max_top_k:
            raise InputError("serve setting default_top_k exceeds max_top_k")
        matcher_spec(self.matcher)  # an unknown matcher raises InputError
        if self.runtime is not None:
            check_runtime(self.runtime)
        if any(not k for k in self.api_keys):
            raise InputError("an API key is empty")

    def verify(self) -> VerifyConfig:
        """The verifier's configuration: ``verify_config`` as given, or the shipped default."""
        if not self.verify_config:
            return VerifyConfig.shipped(self.matcher)
        return VerifyConfig.from_dict(self.verify_config)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_dict(cls, data: dict) -> ServeSettings:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown serve settings {unknown}; known: {sorted(known)}")
        data = dict(data)
        if "api_keys" in data:
            data["api_keys"] = tuple(data["api_keys"])
        return cls(**data)

    @classmethod
    def from_env(cls) -> ServeSettings:
        text = os.environ.get(SETTINGS_ENV)
        if not text:
            raise InputError(f"${SETTINGS_ENV} is not set: start the service with flowverify serve")
        return cls.from_dict(json.loads(text))


def api_keys_from_env() -> tuple[str, ...]:
    """Keys in ``$FLOWVERIFY_API_KEY`` (comma-separated), blanks dropped."""
    return tuple(k.strip() for k in os.environ.get(API_KEY_ENV, "").split(",") if k.strip())
