"""``/docs``: Swagger UI from files installed with the package (the serve extra's
``fastapi-offline`` ships Swagger UI's script and style sheet), not from a CDN, so the page works
on a machine without internet access. FastAPI's own ``/docs`` and ``/redoc`` load their files
from jsDelivr; the app turns them off (``docs_url=None, redoc_url=None``) and :func:`add_docs`
serves this page instead.
"""

from __future__ import annotations

from importlib import resources

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

DOCS_URL = "/docs"
STATIC_URL = "/docs/static"  # swagger-ui-bundle.js, swagger-ui.css, favicon.png


def swagger_files() -> str:
    """The folder of Swagger UI's files in the installed ``fastapi_offline`` package."""
    return str(resources.files("fastapi_offline") / "static")


def add_docs(app: FastAPI) -> None:
    """Serve Swagger UI at :data:`DOCS_URL`, its files under :data:`STATIC_URL`."""
    app.mount(STATIC_URL, StaticFiles(directory=swagger_files()), name="docs-static")
    oauth2 = app.swagger_ui_oauth2_redirect_url

    @app.get(DOCS_URL, include_in_schema=False)
    async def docs(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - API",
            swagger_js_url=f"{root}{STATIC_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{STATIC_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{STATIC_URL}/favicon.png",
            oauth2_redirect_url=f"{root}{oauth2}" if oauth2 else None,
        )

    if oauth2:

        @app.get(oauth2, include_in_schema=False)
        async def oauth2_redirect() -> HTMLResponse:
            return get_swagger_ui_oauth2_redirect_html()
