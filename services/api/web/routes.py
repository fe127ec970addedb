"""The web app and the offline API docs, served by the API process (no second backend).

``/`` and every app route (``/jobs/{id}``, ``/sites``, ...) answer the same ``index.html``; the
app's modules, stylesheet, worker and the docs' assets are under ``/app/``, built from npm
packages by ``web/build.mjs`` into ``services/api/web/static/`` (shipped in the Python
package: no Node at run time). Files over 16 kB are stored gzipped (``name.gz``) and sent with
``Content-Encoding: gzip``. ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) load nothing from a
CDN. Every page carries a strict Content-Security-Policy: scripts and styles from this origin
only, no inline script, connections to this origin and the object store's download origin.
"""

from __future__ import annotations

import gzip
import mimetypes
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, Response

from pirqa.config import Settings
from services.api.errors import ApiError, NotFound

STATIC = Path(__file__).with_name("static")
# the app's client-side routes: each is a deep link that must load the app
APP_ROUTES = ("/", "/sites", "/sites/{site_id}", "/uploads", "/jobs", "/jobs/{job_id}",
              "/webhooks")
# Swagger UI and ReDoc set inline styles and ReDoc starts a worker from a blob: their pages
# allow that, still with scripts from this origin only
DOCS_CSP = ("default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
            "font-src 'self'; base-uri 'none'; frame-ancestors 'none'")
TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html",
         ".png": "image/png", ".json": "application/json", ".wasm": "application/wasm"}
_NOT_BUILT = ("the web app is not built here; run 'npm ci && npm run build' in web/ "
              "(scripts/install.sh does it)")

router = APIRouter(include_in_schema=False)


def content_security_policy(settings: Settings) -> str:
    """The CSP of the app's pages: this origin, plus the object store for downloads."""
    extra = ""
    if settings.s3_endpoint:
        # presigned artifact URLs point at the object store; the viewer fetches them
        endpoint = settings.s3_endpoint
        if "://" not in endpoint:
            endpoint = ("https://" if settings.s3_secure else "http://") + endpoint
        parts = urlsplit(endpoint)
        extra = f" {parts.scheme}://{parts.netloc}"
    # 'wasm-unsafe-eval' lets the viewer compile laz-perf's WebAssembly (it allows no eval)
    return ("default-src 'none'; script-src 'self' 'wasm-unsafe-eval'; worker-src 'self'; "
            "style-src 'self'; "
            f"img-src 'self' blob: data:{extra}; connect-src 'self'{extra}; "
            "font-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")


def _security_headers(csp: str) -> dict[str, str]:
    return {"Content-Security-Policy": csp, "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer"}


def _page(name: str, csp: str) -> Response:
    path = STATIC / name
    if not path.is_file():
        raise ApiError(_NOT_BUILT, status_code=503, code="unavailable")
    return FileResponse(path, media_type="text/html",
                        headers={**_security_headers(csp), "Cache-Control": "no-cache"})


async def _index(request: Request) -> Response:
    return _page("index.html", request.app.state.csp)


for _route in APP_ROUTES:
    router.add_api_route(_route, _index, methods=["GET", "HEAD"], response_class=HTMLResponse)


@router.get("/docs", response_class=HTMLResponse)
async def swagger_ui() -> Response:
    return _page("docs.html", DOCS_CSP)


@router.get("/redoc", response_class=HTMLResponse)
async def redoc() -> Response:
    return _page("redoc.html", DOCS_CSP)


def asset_path(name: str) -> tuple[Path, bool] | None:
    """The built file for ``/app/<name>`` and whether it is stored gzipped; None when there is
    none (names outside the static folder included)."""
    root = STATIC.resolve()
    for candidate, zipped in ((STATIC / name, False), (STATIC / f"{name}.gz", True)):
        resolved = candidate.resolve()
        if resolved.is_relative_to(root) and resolved.is_file():
            return resolved, zipped
    return None


@router.get("/app/{name:path}")
async def asset(name: str, request: Request) -> Response:
    """A built file of the app or the docs, gzipped on the wire where it is stored so."""
    found = asset_path(name)
    if found is None:
        if not STATIC.is_dir():
            raise ApiError(_NOT_BUILT, status_code=503, code="unavailable")
        raise NotFound(f"the web app has no file {name!r}")
    path, zipped = found
    suffix = Path(name).suffix
    media = TYPES.get(suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"
    headers = {**_security_headers(request.app.state.csp), "Cache-Control": "no-cache"}
    if not zipped:
        return FileResponse(path, media_type=media, headers=headers)
    headers["Vary"] = "Accept-Encoding"
    if "gzip" in request.headers.get("accept-encoding", "").lower():
        return FileResponse(path, media_type=media,
                            headers={**headers, "Content-Encoding": "gzip"})
    return Response(gzip.decompress(path.read_bytes()), media_type=media, headers=headers)


def install(app: FastAPI, settings: Settings) -> None:
    """Serve the app, its assets and the offline docs on ``app``."""
    app.state.csp = content_security_policy(settings)
    app.include_router(router)
