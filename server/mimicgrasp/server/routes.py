"""The routes, thin: read the request (dependencies on ``app.state``), call the service,
return bytes. Every status each operation can answer is declared here, so the OpenAPI
document is FastAPI's own (schemathesis checks the server against it)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterator, Sequence
from typing import Annotated, Any, Literal

import anyio
import orjson
from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel

from mimicgrasp.core import meshes
from mimicgrasp.core.approach import Approach
from mimicgrasp.core.errors import InvalidMeshError, RolloutTimeout, UnknownMeshError
from mimicgrasp.core.meshes import MeshAsset, MeshLimits
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import RolloutResult, best_candidate, until_held
from mimicgrasp.wire import (
    EXTENT_MAX_M,
    EXTENT_MIN_M,
    MESH_ID_PATTERN,
    MESH_MEDIA_TYPES,
    UNKNOWN_OBJECT_PROBLEM,
    GraspRequest,
    GraspResponse,
    ObjectInfo,
    PolicyInfo,
    PolicyList,
    Problem,
)

from .cache import cache_key, canonical, etag_of, grasp_headers, simulation_key
from .errors import GLB, PROBLEM, ServiceError
from .forms import GraspQuery, repeated_parameters, to_request
from .headers import choose, etag_matches, key_ok, value
from .meshstore import MeshStore, upload
from .service import PolicyRegistry, approaches, grasp_glb, grasp_json, simulate
from .state import STATIC, Gate, State


# The dependencies are async: FastAPI runs a plain function in its thread pool, a thread hop
# per dependency per request.
async def get_state(request: Request) -> State:
    state: State = request.app.state.mimicgrasp
    return state


StateDep = Annotated[State, Depends(get_state)]


async def require_key(request: Request, state: StateDep) -> None:
    if not key_ok(state.settings.api_key, value(request.scope["headers"], b"x-api-key")):
        raise ServiceError(401, "Unauthorized", "missing or wrong X-API-Key header")


async def single_query(request: Request) -> None:
    """Each query parameter once: FastAPI would silently take the last of several."""
    errors = repeated_parameters(request.scope["query_string"])
    if errors:
        raise RequestValidationError(errors)


async def registry(state: StateDep) -> PolicyRegistry:
    if state.registry is None:  # only before the lifespan has loaded the policies
        raise ServiceError(503, "Not ready", "policies are still loading", {"Retry-After": "1"})
    return state.registry


RegistryDep = Annotated[PolicyRegistry, Depends(registry)]
FormatQuery = Annotated[
    str | None,
    Query(description="Response format; overrides Accept.", json_schema_extra={"enum": ["json", "glb"]}),
]

_WHY = {
    304: "Not modified: If-None-Match matched the ETag.",
    400: "A repeated single-valued header, or a malformed Accept.",
    401: "Missing or wrong X-API-Key (only when the server has a key).",
    404: "Unknown policy, or a mesh this replica does not hold (type "
    + UNKNOWN_OBJECT_PROBLEM
    + ": upload it again).",
    406: "Accept or format= asks for something other than JSON or GLB.",
    413: "Request body too large.",
    415: "The body is not JSON in UTF-8, or has a Content-Encoding.",
    422: "The request names a bad value; the detail says which and what was expected.",
    500: "The simulation diverged or the policy misbehaved; x-should-retry: false (a retry fails alike).",
    503: "Overloaded, draining or timed out; retry after Retry-After seconds.",
}
_PROBLEM_SCHEMA = Problem.model_json_schema()


def _responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        if code == 304:
            out[code] = {"description": _WHY[code]}
        else:
            out[code] = {"description": _WHY[code], "content": {PROBLEM: {"schema": _PROBLEM_SCHEMA}}}
    return out


GRASP_RESPONSES = {
    200: {"content": {GLB: {"schema": {"type": "string", "format": "binary"}}}},
    **_responses(304, 400, 401, 404, 406, 422, 500, 503),
}

router = APIRouter()
grasp_router = APIRouter(tags=["grasp"], dependencies=[Depends(require_key), Depends(single_query)])


@grasp_router.post(
    "/grasp", response_model=GraspResponse, responses={**GRASP_RESPONSES, **_responses(413, 415)}
)
async def post_grasp(
    req: GraspRequest, request: Request, state: StateDep, policies: RegistryDep, format: FormatQuery = None
) -> Response:
    """Run the policy closed-loop in MuJoCo; answer the joint-angle sequence and metrics."""
    mime = choose(format, value(request.scope["headers"], b"accept"))
    return await grasp(request, state, policies.get(req.policy), req, mime)


@grasp_router.get("/grasp", response_model=GraspResponse, responses=GRASP_RESPONSES)
async def get_grasp(
    query: Annotated[GraspQuery, Query()],
    request: Request,
    state: StateDep,
    policies: RegistryDep,
) -> Response:
    """The same as POST, for loaders that fetch by URL (the scalar fields of the body)."""
    mime = choose(query.format, value(request.scope["headers"], b"accept"))  # type: ignore[attr-defined]
    req = to_request(query)
    return await grasp(request, state, policies.get(req.policy), req, mime)


async def grasp(request: Request, state: State, policy: OnnxPolicy, req: GraspRequest, mime: str) -> Response:
    """One grasp: from the cache, from the rollout already running for the same key, or
    from a new rollout (admitted by the gate: past it, 503)."""
    req = canonical(req)
    if req.object.mesh is not None:
        require_mesh(state, req.object.mesh)
    key = cache_key(req, policy.info.sha256, mime)
    headers = {k.decode(): v.decode() for k, v in grasp_headers(key, None)}
    if etag_matches(value(request.scope["headers"], b"if-none-match"), etag_of(key)):
        return Response(status_code=304, headers=headers)
    cached = state.cache.get(key)
    if cached is not None:
        state.metrics.cache_hits.inc()
        return Response(cached, media_type=mime, headers=headers)
    if state.flight.joining(key) is not None:
        state.metrics.coalesced.inc()
    elif state.draining or not state.gate.try_enter():
        state.metrics.rejections.inc()
        raise ServiceError(
            503,
            "Overloaded",
            "too many grasps in flight; retry later",
            {"Retry-After": str(state.settings.retry_after_s)},
        )

    sim = simulation_key(req, policy.info.sha256)

    async def compute() -> bytes:  # (only the first of identical requests runs it)
        deadline = time.monotonic() + state.settings.request_timeout_s
        try:
            if state.physics.joining(sim) is not None:  # the same grasp in another format
                state.metrics.coalesced.inc()
            results = await state.physics.run(sim, lambda: _rollouts(state, req, policy, deadline))
            with _timed(state, deadline):
                body: bytes = await _limited(state, _answer, req, policy, mime, results)
        finally:
            state.gate.leave()
        state.cache.put(key, body)
        return body

    return Response(await state.flight.run(key, compute), media_type=mime, headers=headers)


async def _limited(state: State, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` in a worker thread, in one slot of the limiter."""
    gate = state.gate
    return await anyio.to_thread.run_sync(_counted, gate, fn, *args, limiter=gate.limiter)


async def _rollouts(
    state: State, req: GraspRequest, policy: OnnxPolicy, deadline: float
) -> list[RolloutResult]:
    """The rollouts a grasp is answered from (each counted), its answer ``best_candidate``."""
    with _timed(state, deadline):
        if req.candidates == 1:  # one thread for the whole physics check, as ever
            results, rollouts = await _limited(state, _in_turn, req, policy, deadline, [], 0)
        else:
            # K candidates (docs/API.md "Approaches"): each its own rollout in its own slot of
            # the limiter, so together they never exceed max_concurrency; then, while none
            # holds clean, the next approaches in turn.
            found = await _limited(state, approaches, req)
            done = await asyncio.gather(
                *(_limited(state, simulate, req, policy, deadline, a) for a in found[: req.candidates]),
                return_exceptions=True,
            )
            # (a candidate whose physics broke is passed over: core.rollout.until_held)
            results, rollouts = await _limited(state, _in_turn, req, policy, deadline, done, len(done))
    state.metrics.rollouts.inc(rollouts)  # every approach run is a rollout
    return results


@contextlib.contextmanager
def _timed(state: State, deadline: float) -> Iterator[None]:
    """The request's ``deadline`` (time.monotonic): it stops a running rollout (the thread
    checks it), and fail_after stops the wait for a worker slot. Either way the answer is 503 and
    the slot is free again."""
    limit = state.settings.request_timeout_s
    try:
        with anyio.fail_after(max(0.0, deadline - time.monotonic())):
            yield
    except (TimeoutError, RolloutTimeout) as exc:
        raise ServiceError(
            503,
            "Timed out",
            f"the grasp took longer than {limit} s",
            {"Retry-After": str(state.settings.retry_after_s)},
        ) from exc


def _counted(gate: Gate, fn: Any, *args: Any) -> Any:
    gate.running += 1  # under the limiter: never above max_concurrency
    gate.peak_running = max(gate.peak_running, gate.running)
    try:
        return fn(*args)
    finally:
        gate.running -= 1


# -- uploaded meshes (docs/API.md "Meshes") ----------------------------------------------------

objects_router = APIRouter(tags=["objects"], dependencies=[Depends(require_key), Depends(single_query)])


async def mesh_store(state: StateDep) -> MeshStore:
    if state.meshes is None:
        raise ServiceError(
            503,
            "Mesh store unavailable",
            f"the mesh store at {state.settings.objects_dir} could not be opened",
        )
    return state.meshes


StoreDep = Annotated[MeshStore, Depends(mesh_store)]


def only_query(*names: str) -> Any:
    """A dependency: any query parameter but ``names`` is a 422 naming it (as GET /grasp's)."""

    async def check(request: Request) -> None:
        unknown = [k for k in request.query_params if k not in names]
        if unknown:
            expected = ", ".join(names) or "none"
            raise RequestValidationError(
                [
                    {
                        "type": "extra_forbidden",
                        "loc": ("query", k),
                        "msg": f"unknown parameter; expected {expected}",
                        "input": request.query_params[k],
                    }
                    for k in unknown
                ]
            )

    return Depends(check)


def require_mesh(state: State, ident: str) -> None:
    """A mesh this replica holds (now its most recently used); else 404 of its own type."""
    if state.meshes is None or not state.meshes.use(ident):
        raise ServiceError(
            404,
            "Unknown object",
            f"mesh {ident!r} is not held by this server; upload it with POST /objects "
            "(the same file gives the same id)",
            type=UNKNOWN_OBJECT_PROBLEM,
        )


_MESH_BODY = {
    "requestBody": {
        "required": True,
        "description": "The mesh file itself: binary glTF, OBJ, or STL (binary or ASCII).",
        "content": {mt: {"schema": {"type": "string", "format": "binary"}} for mt in MESH_MEDIA_TYPES},
    }
}
_OBJECT_WHY = {
    404: "No mesh of this id is held here (type " + UNKNOWN_OBJECT_PROBLEM + ").",
    413: "The body is larger than the mesh limit (MIMICGRASP_MESH_MAX_BYTES).",
    415: f"Content-Type is not one of {', '.join(MESH_MEDIA_TYPES)}, or the body has a Content-Encoding.",
    422: "size or up out of range, or the file is not a usable mesh; the detail says what is wrong.",
}


def _object_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    out = _responses(*codes)
    for code, why in _OBJECT_WHY.items():
        if code in out:
            out[code]["description"] = why
    return out


SizeQuery = Annotated[
    float | None,
    Query(
        ge=EXTENT_MIN_M,
        le=EXTENT_MAX_M,
        allow_inf_nan=False,
        description="The longest extent after scaling, metres; omitted: the file's own units, as metres.",
    ),
]
UpQuery = Annotated[
    Literal["y", "z"] | None,
    Query(description="The file's up axis, turned to Z; omitted: y for glTF and OBJ, z for STL."),
]
IdPath = Annotated[str, Path(pattern=MESH_ID_PATTERN, description="The id POST /objects answered.")]


@objects_router.post(
    "/objects",
    status_code=201,
    response_model=ObjectInfo,
    responses={
        200: {"model": ObjectInfo, "description": "Already held: the same canonical mesh and parameters."},
        **_object_responses(400, 401, 413, 415, 422, 503),
    },
    openapi_extra=_MESH_BODY,
    dependencies=[only_query("size", "up")],
)
async def post_object(
    request: Request, state: StateDep, store: StoreDep, size: SizeQuery = None, up: UpQuery = None
) -> Response:
    """Upload a mesh: canonicalised, checked and decomposed into convex hulls; grasp it by
    its id (``{"object": {"mesh": id}}``). 201 when new, 200 when already held."""
    headers = request.headers
    if (headers.get("content-encoding") or "identity").strip().lower() != "identity":
        raise ServiceError(415, "Unsupported media type", "send the mesh uncompressed (no Content-Encoding)")
    try:
        media_type = next(
            k for k, v in meshes.MEDIA_TYPES.items() if v == meshes.format_of(headers.get("content-type"))
        )
    except InvalidMeshError as exc:
        raise ServiceError(415, "Unsupported media type", str(exc)) from exc
    data = await _bounded_body(request, state.settings.mesh_max_bytes)
    if state.draining or not state.gate.try_enter():
        raise ServiceError(
            503,
            "Overloaded",
            "too many requests in flight; retry later",
            {"Retry-After": str(state.settings.retry_after_s)},
        )
    s = state.settings
    limits = MeshLimits(s.mesh_max_bytes, s.mesh_max_faces, s.mesh_decompose_s, s.mesh_max_hulls)
    try:
        asset, created = await anyio.to_thread.run_sync(
            upload, store, data, media_type, size, up, limits, limiter=state.gate.limiter
        )
    finally:
        state.gate.leave()
    return _object_response(asset, 201 if created else 200)


@objects_router.get(
    "/objects/{mesh_id}",
    response_model=ObjectInfo,
    responses=_object_responses(400, 401, 404, 422),
    dependencies=[only_query()],
)
async def get_object(mesh_id: IdPath, state: StateDep, store: StoreDep) -> Response:
    """The mesh an upload became, as POST /objects answered it."""
    require_mesh(state, mesh_id)
    try:
        asset = await anyio.to_thread.run_sync(meshes.REGISTRY.get, mesh_id)
    except UnknownMeshError:  # its file went since the check
        raise ServiceError(
            404, "Unknown object", f"mesh {mesh_id!r} is not held", type=UNKNOWN_OBJECT_PROBLEM
        ) from None
    return _object_response(asset, 200)


def _object_response(asset: MeshAsset, status: int) -> Response:
    return Response(
        orjson.dumps(asset.info()),
        status_code=status,
        media_type="application/json",
        headers={"Location": f"/objects/{asset.id}"},
    )


async def _bounded_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ServiceError(
            413, "Body too large", f"a mesh upload must be at most {limit} bytes, got {declared}"
        )
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ServiceError(413, "Body too large", f"a mesh upload must be at most {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _in_turn(
    req: GraspRequest,
    policy: OnnxPolicy,
    deadline: float,
    done: Sequence[RolloutResult | BaseException],
    tried: int,
) -> tuple[list[RolloutResult], int]:
    """``done`` (the outcomes of the request's first ``tried`` approaches), then its next
    approaches one at a time while none holds, up to ``attempts`` rollouts in all
    (core.rollout.until_held); and the rollouts run in all, those whose physics broke included."""
    ran = 0

    def one(a: Approach) -> RolloutResult:
        nonlocal ran
        ran += 1
        return simulate(req, policy, deadline, a)

    results = until_held(one, approaches(req)[tried : req.attempts], done)
    return results, tried + ran


def _answer(req: GraspRequest, policy: OnnxPolicy, mime: str, results: list[RolloutResult]) -> bytes:
    """The best of the candidates' results (core.rollout.best_candidate), serialised."""
    res = results[best_candidate(results)]
    return grasp_glb(req, policy, res, results) if mime == GLB else grasp_json(req, policy, res, results)


@router.get("/", include_in_schema=False)
async def viewer() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/healthz", tags=["ops"])
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


class Readiness(BaseModel):
    status: str
    policies: list[str]


@router.get(
    "/readyz",
    tags=["ops"],
    response_model=Readiness,
    responses={
        503: {"model": Readiness, "description": "Not ready: loading, no policy, or draining after SIGTERM."}
    },
)
async def readyz(state: StateDep) -> Response:
    ready = state.registry is not None and bool(state.registry.policies) and not state.draining
    body = {
        "status": "ready" if ready else "not ready",
        "policies": sorted(state.registry.policies) if state.registry else [],
    }
    return Response(orjson.dumps(body), status_code=200 if ready else 503, media_type="application/json")


@router.get(
    "/policies",
    tags=["grasp"],
    response_model=PolicyList,
    dependencies=[Depends(require_key)],
    responses=_responses(401),
)
async def policies(policies: RegistryDep) -> PolicyList:
    return PolicyList(
        policies=[
            PolicyInfo(
                name=n,
                version=p.policy.info.version,
                sha256=p.policy.info.sha256,
                metadata={k: v for k, v in p.policy.info.metadata.items() if k != "obs_layout"},
                card=p.card,
            )
            for n, p in sorted(policies.policies.items())
        ]
    )


@router.get("/metrics", tags=["ops"], response_class=PlainTextResponse)
async def metrics(state: StateDep) -> Response:
    state.metrics.in_flight.set(state.gate.running)
    state.metrics.peak.set(state.gate.peak_running)
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
