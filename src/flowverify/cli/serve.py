"""The service: ``flowverify serve``, its arguments, and the start of uvicorn (one process per
worker)."""

from __future__ import annotations

import argparse
import os
import tempfile

from flowverify.cli.options import add_min_probability_option, add_runtime_option
from flowverify.detect import DEFAULT_WEIGHTS
from flowverify.errors import InputError
from flowverify.formats.templates import load_templates
from flowverify.serve import INSTALL_HINT
from flowverify.serve.settings import SETTINGS_ENV, ServeSettings, api_keys_from_env
from flowverify.verify.config import VerifyConfig
from flowverify.verify.registry import MATCHERS


def register(sub) -> None:
    """Register ``serve`` on the ``flowverify`` subcommands."""
    p = sub.add_parser(
        "serve", help="the detector and verifier as an HTTP service (FastAPI + uvicorn)"
    )
    p.add_argument("--objects", required=True, help="template list (OBJECTS.json), read-only")
    p.add_argument("--store", help="directory for objects enrolled through the API (created)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1, help="processes, each with its own models")
    p.add_argument("--matcher", choices=tuple(MATCHERS), default="flowmatchnet")
    p.add_argument(
        "--config",
        default=None,
        help="verify settings as in 'verify --config': default (the shipped config), paper, "
        "or a JSON file of settings over the shipped ones",
    )
    p.add_argument("--verify-weights", help="FlowMatchNet weights: a shipped name or a file")
    p.add_argument("--weights", default=DEFAULT_WEIGHTS, help="detector weights name or file")
    add_min_probability_option(p)
    add_runtime_option(p)
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per worker (default: cores / workers)",
    )
    p.add_argument("--queue-size", type=int, default=16, help="requests per worker before 503")
    p.add_argument("--max-body-mb", type=float, default=20.0)
    p.add_argument("--max-pixels", type=int, default=25_000_000, help="per decoded image")
    p.add_argument("--max-photos", type=int, default=16, help="photos per enrolled object")
    p.add_argument(
        "--api-key",
        action="append",
        default=[],
        help="require 'Authorization: Bearer KEY' on /v1 (repeatable; or $FLOWVERIFY_API_KEY)",
    )
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=cmd_serve)


def settings_from_args(args: argparse.Namespace):
    """The :class:`ServeSettings` of the parsed arguments; the objects list is checked now."""
    load_templates(args.objects)  # a bad list stops here, with exit status 2, not in a worker
    if args.workers < 1:
        raise InputError("--workers must be at least 1")
    # a bad file or key stops here too
    config = VerifyConfig.resolve(
        args.config, args.verify_weights, args.min_probability, args.matcher
    )
    return ServeSettings(
        objects=os.path.abspath(args.objects),
        store=os.path.abspath(args.store) if args.store else None,
        matcher=args.matcher,
        verify_config=config.to_dict(),
        weights=args.weights,
        threads=args.threads or max(1, (os.cpu_count() or 1) // args.workers),
        queue_size=args.queue_size,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        max_pixels=args.max_pixels,
        max_photos=args.max_photos,
        api_keys=tuple(args.api_key) + api_keys_from_env(),
        runtime=args.runtime,
    )


def cmd_serve(args) -> int:
    try:
        import uvicorn
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    settings = settings_from_args(args)
    os.environ[SETTINGS_ENV] = settings.to_json()
    if args.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        # one /metrics for all workers: each writes its values under this folder
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="flowverify-metrics-")
    uvicorn.run(
        "flowverify.serve.app:app_from_env",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=args.log_level,
    )
    return 0
