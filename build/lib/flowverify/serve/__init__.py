"""``flowverify serve``: the detector and verifiers as an HTTP service (FastAPI + uvicorn).

Modules, in request order: :mod:`.settings` (limits and options, one frozen dataclass),
:mod:`.images` (upload bytes to an RGB array, pixel limit checked before decoding),
:mod:`.store` (objects enrolled through the API, crash-safe on disk), :mod:`.engine` (the
library's Detector and Verifier, confined to one inference thread per worker), :mod:`.app` (the
routes, bounded queue, errors, API keys, metrics) and :mod:`.cli` (the subcommand). The client is
:mod:`flowverify.client`. Install with ``pip install -c constraints.txt -e ".[serve]"``.
"""

from __future__ import annotations

INSTALL_HINT = 'the service needs the serve extra: pip install -c constraints.txt -e ".[ml,serve]"'
