"""``create_app(settings)``: the grasp service. Routes are thin: parse, call the service,
return bytes. Rollouts run in worker threads, at most ``max_concurrency`` at once, with a
bounded queue; past it the answer is 503 with Retry-After."""

from __future__ import annotations

import asyncio
import hmac
import logging
import signal
import threading
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from types import FrameType
from typing import Annotated, Any, Literal

import anyio
import orjson
from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from pydantic import ValidationError
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mimicgrasp import wire
from mimicgrasp.core.errors import MimicGraspError, RolloutTimeout
from mimicgrasp.core.parallel import one_blas_thread
from mimicgrasp.wire import GraspRequest, GraspResponse, PolicyInfo, PolicyList

from . import errors
from .errors import GLB, JSON, ServiceError
from .hotpath import HotCache
from .openapi import openapi_document
from .service import PolicyRegistry, ResponseCache, cache_key, grasp_glb, grasp_json, simulate
from .settings import Settings

log = logging.getLogger("mimicgrasp.server")
STATIC = Path(__file__).parent / "static"


class Gate:
    """Admission control: ``limit`` rollouts at once, ``queue`` more waiting, the rest refused."""

    def __init__(self, limit: int, queue: int) -> None:
        self.limiter = anyio.CapacityLimiter(limit)
        self.capacity = limit + queue
        self.admitted = 0
        self.running = 0
        self.peak_running = 0

    def try_enter(self) -> bool:
        if self.admitted >= self.capacity:
            return False
        self.admitted += 1
        return True

    def leave(self) -> None:
        self.admitted -= 1


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "mimicgrasp_requests_total", "HTTP requests", ["route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "mimicgrasp_request_seconds", "request latency", ["route"], registry=self.registry
        )
        self.rollouts = Counter("mimicgrasp_rollouts_total", "rollouts simulated", registry=self.registry)
        self.cache_hits = Counter(
            "mimicgrasp_cache_hits_total", "responses served from cache", registry=self.registry
        )
        self.rejections = Counter(
            "mimicgrasp_rejections_total", "requests refused for load", registry=self.registry
        )
        self.in_flight = Gauge(
            "mimicgrasp_rollouts_in_flight", "rollouts running now", registry=self.registry
        )
        self.peak = Gauge(
            "mimicgrasp_rollouts_in_flight_peak", "most rollouts at once", registry=self.registry
        )


class State:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.registry: PolicyRegistry | None = None
        self.cache = ResponseCache(settings.cache_entries)
        self.gate = Gate(settings.max_concurrency, settings.max_queue)
        self.metrics = Metrics()
        self.draining = False


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    one_blas_thread()  # parallelism is across requests (mimicgrasp.core.parallel)
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state.registry = PolicyRegistry(settings.policies)
        if not state.registry.policies:
            log.error("no policy could be loaded from %s", settings.policies)
        _drain_on_sigterm(state)
        yield
        state.draining = True

    app = FastAPI(
        title="MimicGrasp",
        version="0.1.0",
        summary="Learned, physics-checked hand grasps for any object size.",
        lifespan=lifespan,
    )
    app.openapi = lambda: openapi_document(app)  # type: ignore[method-assign]
    app.state.mimicgrasp = state
    app.add_exception_handler(RequestValidationError, errors.validation_handler)
    app.add_exception_handler(ServiceError, errors.service_handler)
    app.add_exception_handler(MimicGraspError, errors.domain_handler)
    app.add_exception_handler(StarletteHTTPException, errors.http_handler)
    app.add_middleware(
        HotCache,
        entries=settings.cache_entries,
        max_body_bytes=settings.max_body_bytes,
        api_key=settings.api_key,
        on_hit=state.metrics.cache_hits.inc,
    )
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["*"],
            expose_headers=["ETag"],
        )
    _routes(app, state)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(ObserveMiddleware, metrics=state.metrics)
    return app


ROUTES = ("/grasp", "/policies", "/healthz", "/readyz")


class ObserveMiddleware:
    """Request ids and Prometheus figures, as plain ASGI (Starlette's BaseHTTPMiddleware
    costs a task and a queue per request, which shows on the cache-hit path)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        incoming = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = (incoming or uuid.uuid4().hex)[:64]
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                MutableHeaders(scope=message).append("X-Request-ID", rid)
            await send(message)

        await self.app(scope, receive, send_with_id)
        route = scope["path"] if scope["path"] in ROUTES else "other"
        self.metrics.requests.labels(route, str(status)).inc()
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


def _check_key(state: State) -> Callable[[Request], Awaitable[None]]:
    # async: FastAPI would run a plain function in its thread pool, a thread hop per request.
    async def check(request: Request) -> None:
        want = state.settings.api_key
        if want is None:
            return
        got = request.headers.get("x-api-key", "")
        if not hmac.compare_digest(got.encode(), want.encode()):
            raise ServiceError(401, "Unauthorized", "missing or wrong X-API-Key header")

    return check


FORMATS = {"json": JSON, "glb": GLB}
# Documented as an enum, checked by _negotiate: anything else is 406 (not 422), as the
# format is content negotiation.
FORMAT_QUERY = Query(
    description="Response format; overrides Accept.", json_schema_extra={"enum": list(FORMATS)}
)


def _negotiate(request: Request, fmt: str | None) -> str:
    """``format=`` wins; else the first acceptable type in Accept (JSON for */*)."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise ServiceError(
                406, "Not acceptable", f"format must be 'json' or 'glb', got {fmt!r}", {"Vary": "Accept"}
            )
        return FORMATS[fmt]
    accept = request.headers.get("accept", "*/*")
    for part in accept.split(","):
        kind = part.split(";")[0].strip().lower()
        if kind in (JSON, "application/*", "*/*"):
            return JSON
        if kind in (GLB, "model/*"):
            return GLB
    raise ServiceError(
        406,
        "Not acceptable",
        f"this server answers {JSON} or {GLB}; Accept was {accept!r}",
        {"Vary": "Accept"},
    )


async def _body(request: Request, state: State) -> GraspRequest:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != JSON:
        raise ServiceError(
            415, "Unsupported media type", f"expected Content-Type {JSON}, got {ctype or 'none'!r}"
        )
    declared = request.headers.get("content-length")
    limit = state.settings.max_body_bytes
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ServiceError(
            413, "Body too large", f"request body must be at most {limit} bytes, got {declared}"
        )
    raw = b""
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > limit:
            raise ServiceError(413, "Body too large", f"request body must be at most {limit} bytes")
    try:
        data = orjson.loads(raw)  # orjson refuses NaN and Infinity, as JSON does
    except orjson.JSONDecodeError as exc:
        raise ServiceError(422, "Invalid request", f"body is not valid JSON: {exc}") from exc
    try:
        return GraspRequest.model_validate(data)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from exc


def _registry(state: State) -> PolicyRegistry:
    if state.registry is None:  # only before the lifespan has loaded the policies
        raise ServiceError(503, "Not ready", "policies are still loading", {"Retry-After": "1"})
    return state.registry


async def _grasp(request: Request, state: State, req: GraspRequest, mime: str) -> Response:
    policy = _registry(state).get(req.policy)
    key = cache_key(req, policy, mime)
    etag = f'"{key[:32]}"'
    headers = {"ETag": etag, "Vary": "Accept", "Cache-Control": "public, max-age=3600"}
    if request.headers.get("if-none-match") in (etag, "*"):
        return Response(status_code=304, headers=headers)
    cached = state.cache.get(key)
    if cached is not None:
        state.metrics.cache_hits.inc()
        return Response(cached, media_type=mime, headers=headers)
    if state.draining or not state.gate.try_enter():
        state.metrics.rejections.inc()
        raise ServiceError(
            503,
            "Overloaded",
            "too many grasps in flight; retry later",
            {"Retry-After": str(state.settings.retry_after_s)},
        )
    limit = state.settings.request_timeout_s
    # The deadline stops a running rollout (the thread checks it); fail_after stops the wait
    # for a rollout slot. Either way the answer is 503 and the slot is free again.
    deadline = time.monotonic() + limit
    try:
        with anyio.fail_after(limit):
            body = await anyio.to_thread.run_sync(
                _compute, state.gate, req, policy, mime, deadline, limiter=state.gate.limiter
            )
    except (TimeoutError, RolloutTimeout) as exc:
        raise ServiceError(
            503,
            "Timed out",
            f"the grasp took longer than {state.settings.request_timeout_s} s",
            {"Retry-After": str(state.settings.retry_after_s)},
        ) from exc
    finally:
        state.gate.leave()
    state.metrics.rollouts.inc()
    state.cache.put(key, body)
    return Response(body, media_type=mime, headers=headers)


def _compute(gate: Gate, req: GraspRequest, policy: Any, mime: str, deadline: float) -> bytes:
    gate.running += 1  # under the limiter: never above max_concurrency
    gate.peak_running = max(gate.peak_running, gate.running)
    try:
        res = simulate(req, policy, deadline)
        return grasp_glb(req, policy, res) if mime == GLB else grasp_json(req, policy, res)
    finally:
        gate.running -= 1


def _routes(app: FastAPI, state: State) -> None:
    auth = [Depends(_check_key(state))]

    @app.post(
        "/grasp",
        dependencies=auth,
        response_model=GraspResponse,
        tags=["grasp"],
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {JSON: {"schema": {"$ref": "#/components/schemas/GraspRequest"}}},
            }
        },
    )
    async def post_grasp(request: Request, format: Annotated[str | None, FORMAT_QUERY] = None) -> Response:
        """Run the policy closed-loop in MuJoCo; answer the joint-angle sequence and metrics."""
        mime = _negotiate(request, format)
        return await _grasp(request, state, await _body(request, state), mime)

    @app.get("/grasp", dependencies=auth, response_model=GraspResponse, tags=["grasp"])
    async def get_grasp(
        request: Request,
        shape: Annotated[Literal["sphere", "cube", "cylinder"], Query(description="Object primitive.")],
        scale: Annotated[float, Query(ge=wire.SCALE_MIN, le=wire.SCALE_MAX, allow_inf_nan=False)],
        finger_scale: Annotated[
            float, Query(ge=wire.FINGER_SCALE_MIN, le=wire.FINGER_SCALE_MAX, allow_inf_nan=False)
        ] = 1.0,
        policy: Annotated[str, Query(pattern=wire.POLICY_NAME_PATTERN)] = "default",
        seed: Annotated[int, Query(ge=0, le=wire.SEED_MAX)] = 0,
        fps: Annotated[int, Query(ge=wire.FPS_MIN, le=wire.FPS_MAX)] = wire.FPS_DEFAULT,
        skeleton: Annotated[Literal["native", "mixamo", "webxr", "vrm"], Query()] = "native",
        side: Annotated[Literal["right", "left"], Query()] = "right",
        root: Annotated[Literal["world", "wrist"], Query()] = "world",
        format: Annotated[str | None, FORMAT_QUERY] = None,
    ) -> Response:
        """The same as POST, for loaders that fetch by URL."""
        mime = _negotiate(request, format)
        data = {
            "object": {"shape": shape, "scale": scale},
            "hand": {"finger_scale": finger_scale, "side": side},
            "policy": policy,
            "seed": seed,
            "fps": fps,
            "skeleton": skeleton,
            "root": root,
        }
        try:
            req = GraspRequest.model_validate(data)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors()) from exc
        return await _grasp(request, state, req, mime)

    @app.api_route("/grasp", methods=["PUT", "PATCH", "DELETE", "OPTIONS"], include_in_schema=False)
    async def grasp_other_method(request: Request) -> Response:
        # One resource, two routes (GET, POST): without this Starlette's 405 names only one.
        raise ServiceError(
            405,
            "Method not allowed",
            f"/grasp answers GET and POST, got {request.method}",
            {"Allow": "GET, HEAD, POST"},
        )

    @app.get("/", include_in_schema=False)
    async def viewer() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/healthz", tags=["ops"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"])
    async def readyz() -> Response:
        ready = state.registry is not None and bool(state.registry.policies) and not state.draining
        body = {
            "status": "ready" if ready else "not ready",
            "policies": sorted(state.registry.policies) if state.registry else [],
        }
        return Response(orjson.dumps(body), status_code=200 if ready else 503, media_type=JSON)

    @app.get("/policies", dependencies=auth, response_model=PolicyList, tags=["grasp"])
    async def policies() -> PolicyList:
        registry = _registry(state)
        return PolicyList(
            policies=[
                PolicyInfo(
                    name=n,
                    version=p.policy.info.version,
                    sha256=p.policy.info.sha256,
                    metadata={k: v for k, v in p.policy.info.metadata.items() if k != "obs_layout"},
                    card=p.card,
                )
                for n, p in sorted(registry.policies.items())
            ]
        )

    @app.get("/metrics", tags=["ops"])
    async def metrics() -> Response:
        state.metrics.in_flight.set(state.gate.running)
        state.metrics.peak.set(state.gate.peak_running)
        return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
