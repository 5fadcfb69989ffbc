"""``create_app(settings)``: the grasp service. Routes are thin (``routes.py``); rollouts run
in worker threads, at most ``max_concurrency`` at once, with a bounded queue; past it the
answer is 503 with Retry-After. One process serves one container (docs/DEPLOY.md)."""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from types import FrameType

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mimicgrasp.core import meshes
from mimicgrasp.core.errors import MimicGraspError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.handmesh import hand_mesh
from mimicgrasp.core.parallel import one_blas_thread

from . import errors
from .errors import ServiceError
from .hotpath import Front
from .meshstore import MeshStore
from .routes import grasp_router, objects_router, router
from .service import PolicyRegistry
from .settings import Settings
from .state import STATIC, Metrics, State

log = logging.getLogger("mimicgrasp.server")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    one_blas_thread()  # parallelism is across requests (mimicgrasp.core.parallel)
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state.registry = PolicyRegistry(settings.policies)
        if not state.registry.policies:
            log.error("no policy could be loaded from %s", settings.policies)
        try:
            state.meshes = MeshStore(settings.objects_dir, settings.objects_bytes)
            meshes.REGISTRY.add_source(state.meshes.get)
        except OSError as exc:  # grasps of primitives still serve; /objects answers 503
            log.error("mesh store %s unavailable: %s", settings.objects_dir, exc)
        _drain_on_sigterm(state)
        # The standard hand's drawn mesh (core/handmesh.py, cached per hand) costs about 0.5 s
        # to build: build it before the server is ready, so the first GLB does not wait for it
        # (and no request shares the cores with the build).
        await asyncio.to_thread(hand_mesh, HandSpec())
        yield
        state.draining = True
        if state.meshes is not None:
            meshes.REGISTRY.remove_source(state.meshes.get)

    app = FastAPI(
        title="MimicGrasp",
        version="0.1.0",
        summary="Learned, physics-checked hand grasps for any object size.",
        lifespan=lifespan,
        # No redirect from /grasp/ to /grasp: Starlette builds it from the Host header.
        redirect_slashes=False,
        docs_url=None,
        redoc_url=None,
    )
    app.state.mimicgrasp = state
    app.add_exception_handler(RequestValidationError, errors.validation_handler)
    app.add_exception_handler(ServiceError, errors.service_handler)
    app.add_exception_handler(MimicGraspError, errors.domain_handler)
    app.add_exception_handler(StarletteHTTPException, errors.http_handler)
    app.include_router(grasp_router)
    app.include_router(objects_router)
    app.include_router(router)
    _docs(app)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(Front, state=state)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "HEAD", "POST"],
            allow_headers=["*"],
            expose_headers=["ETag"],
        )
    app.add_middleware(ObserveMiddleware, metrics=state.metrics)
    return app


def _docs(app: FastAPI) -> None:
    """/docs and /redoc from the package's own copies of swagger-ui-dist 5.36.0 and redoc
    2.5.4 (static/, with their licences), so that they work offline."""

    @app.get("/docs", include_in_schema=False)
    async def swagger() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=f"{app.title} API",
            swagger_js_url="/static/swagger-ui-bundle.js",
            swagger_css_url="/static/swagger-ui.css",
            swagger_favicon_url="data:,",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url="/openapi.json",
            title=f"{app.title} API",
            redoc_js_url="/static/redoc.standalone.js",
            redoc_favicon_url="data:,",
            with_google_fonts=False,
        )


ROUTES = ("/grasp", "/objects", "/policies", "/healthz", "/readyz")


class ObserveMiddleware:
    """Request ids and Prometheus figures, as plain ASGI (Starlette's BaseHTTPMiddleware
    costs a task and a queue per request, which shows on the cache-hit path). Every outcome
    is counted: a client that left before its answer as 499 (no traceback: nothing is
    wrong with the server), an exception as 500."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        incoming = next((v for k, v in scope["headers"] if k == b"x-request-id"), b"").decode("latin-1")
        rid = (incoming or uuid.uuid4().hex)[:64]
        status: int | None = None

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                MutableHeaders(scope=message).append("X-Request-ID", rid)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except ClientDisconnect:
            status = 499
        except BaseException:
            status = 500 if status is None else status
            raise
        finally:
            route = scope["path"] if scope["path"] in ROUTES else "other"
            self.metrics.requests.labels(route, str(status or 499)).inc()
            self.metrics.latency.labels(route).observe(time.perf_counter() - t0)


def _drain_on_sigterm(state: State) -> None:
    """SIGTERM first turns readiness to 503 (new grasps get 503 + Retry-After), and only
    ``drain_s`` later hands the signal to uvicorn, which closes the listener, lets in-flight
    requests finish and exits: load balancers see the replica leave before it goes.
    Outside uvicorn (tests, other servers) the previous handler is a no-op."""
    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers belong to the main thread (a test client runs elsewhere)
    previous = signal.getsignal(signal.SIGTERM)
    if not callable(previous):
        return
    loop = asyncio.get_running_loop()

    def on_term(signum: int, frame: FrameType | None) -> None:
        if state.draining:
            return
        state.draining = True
        log.info("SIGTERM: not ready; draining for %.1f s before shutdown", state.settings.drain_s)
        loop.call_soon_threadsafe(loop.call_later, state.settings.drain_s, previous, signum, frame)

    signal.signal(signal.SIGTERM, on_term)
