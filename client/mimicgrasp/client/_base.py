"""What the sync and async clients share: request building (validated locally with the
wire models), response parsing, status-to-exception mapping and the retry decision. The
I/O halves in ``_sync`` and ``_async`` only send and sleep."""

from __future__ import annotations

import math
import os
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from email.utils import parsedate_to_datetime
from pathlib import Path
from time import time
from typing import Any

import httpx
from pydantic import ValidationError

from mimicgrasp.wire import (
    ALL_SHAPES,
    ATTEMPTS_DEFAULT,
    UNKNOWN_OBJECT_PROBLEM,
    Frames,
    GraspRequest,
    GraspResponse,
    Metrics,
    ObjectInfo,
    ObjectRequest,
    PolicyList,
    describe_errors,
)

from . import _constants as C
from .errors import APIError, LocalValidationError, MeshFileError, error_for

JSON = "application/json"
GLB = "model/gltf-binary"
# The media types of POST /objects, by file suffix (docs/API.md "Meshes").
MESH_TYPES = {".glb": "model/gltf-binary", ".obj": "model/obj", ".stl": "model/stl"}
MESH_UP = ("y", "z")
# The problem type's last segment (after its last "/" or ":", URL or URN alike) of a grasp
# naming a mesh this replica does not hold.
FingerScale = float | Sequence[float] | Sequence[Sequence[float]]
# What ``grasp`` takes as its object: a shape's name (with scale or its size keywords), a
# mesh file's path (.glb, .obj, .stl: uploaded first), or a whole ``Object``
# (``mimicgrasp.wire.ObjectRequest``); ``mesh=<id>`` names an uploaded mesh instead.
ObjectLike = str | os.PathLike[str] | ObjectRequest
MeshSource = str | os.PathLike[str] | bytes


@dataclass(frozen=True)
class GraspResult:
    """A grasp as returned by the service (``response`` is the typed wire model)."""

    response: GraspResponse
    request_id: str | None

    @property
    def metrics(self) -> Metrics:
        """Sim, eta, hold success, ... (docs/API.md "JSON response")."""
        return self.response.metrics

    @property
    def frames(self) -> Frames:
        """Per-frame arrays: time, dof [n][20] rad, euler, joint_quat, wrist and object poses."""
        return self.response.frames

    def to_numpy(self) -> dict[str, Any]:
        """The frames as numpy arrays (time [n], dof [n, 20], euler [n, 15, 3], ...).
        Needs numpy, which the SDK itself does not depend on."""
        try:
            import numpy as np
        except ImportError as exc:  # pragma: no cover - depends on the user's environment
            raise ImportError("GraspResult.to_numpy() needs numpy: pip install numpy") from exc
        return {k: np.asarray(v) for k, v in self.response.frames.model_dump().items()}


@dataclass(frozen=True)
class Call:
    method: str
    path: str
    json: dict[str, Any] | None = None
    accept: str = JSON
    content: bytes | None = None
    content_type: str | None = None
    params: dict[str, str] = field(default_factory=dict)

    def headers(self) -> dict[str, str]:
        h = {"Accept": self.accept}
        if self.content_type:
            h["Content-Type"] = self.content_type
        return h


@dataclass(frozen=True)
class Upload:
    """One POST /objects as the SDK sent it, kept to send again to a replica that lacks the
    mesh (replicas share nothing; the id is a digest, the same on every replica)."""

    source: Path | bytes
    content_type: str
    size: float | None = None
    up: str | None = None

    def call(self) -> Call:
        body = self.source.read_bytes() if isinstance(self.source, Path) else self.source
        params = {k: str(v) for k, v in (("size", self.size), ("up", self.up)) if v is not None}
        return Call("POST", "/objects", content=body, content_type=self.content_type, params=params)

    def key(self) -> tuple[object, ...] | None:
        """The same unchanged file with the same parameters: the id is known, skip the upload."""
        if not isinstance(self.source, Path):
            return None
        st = self.source.stat()
        return (str(self.source.resolve()), st.st_mtime_ns, st.st_size, self.content_type, self.size, self.up)


def is_mesh_path(shape: object) -> bool:
    """A path (``Path``, or a string that is no shape's name and has a suffix): a mesh file."""
    if isinstance(shape, os.PathLike):
        return True
    return isinstance(shape, str) and shape not in ALL_SHAPES and Path(shape).suffix != ""


def upload_of(
    source: MeshSource, size: float | None = None, up: str | None = None, content_type: str | None = None
) -> Upload:
    """Check an upload before any request: the file exists, its suffix (or ``content_type``)
    is one POST /objects takes, ``size`` is a positive length in metres, ``up`` y or z."""
    kinds = ", ".join(MESH_TYPES)
    if content_type is not None and content_type not in MESH_TYPES.values():
        raise MeshFileError(
            f"content_type: expected one of {sorted(set(MESH_TYPES.values()))}, got {content_type!r}"
        )
    if isinstance(source, bytes | bytearray | memoryview):
        if content_type is None:
            raise MeshFileError(f"bytes need content_type= (one of {sorted(set(MESH_TYPES.values()))})")
        data: Path | bytes = bytes(source)
    else:
        path = Path(source)
        ctype = MESH_TYPES.get(path.suffix.lower())
        if content_type is None and ctype is None:
            raise MeshFileError(f"expected a mesh file ending {kinds}, got {path.name!r}")
        if not path.is_file():
            raise MeshFileError(f"no such mesh file: {str(path)!r}")
        content_type = content_type or ctype
        data = path
    if size is not None and (
        isinstance(size, bool) or not isinstance(size, int | float) or not math.isfinite(size) or size <= 0
    ):
        raise MeshFileError(f"size: expected the longest extent in metres (a number > 0), got {size!r}")
    if up is not None and up not in MESH_UP:
        raise MeshFileError(f"up: expected one of {list(MESH_UP)}, got {up!r}")
    assert content_type is not None  # nosec B101 - narrowed above, for mypy
    return Upload(data, content_type, None if size is None else float(size), up)


class BaseClient:
    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        connect_timeout: float = C.CONNECT_TIMEOUT_S,
        read_timeout: float = C.READ_TIMEOUT_S,
        max_retries: int = C.MAX_RETRIES,
    ) -> None:
        self.base_url = (base_url or os.environ.get("MIMICGRASP_URL") or C.DEFAULT_URL).rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("MIMICGRASP_API_KEY")
        self.timeout = httpx.Timeout(read_timeout, connect=connect_timeout)
        self.max_retries = max_retries
        self._rng = random.Random()  # retry jitter, not a secret  # nosec B311
        self._uploads: dict[str, Upload] = {}  # mesh id -> what was sent, to send it again
        self._known: dict[tuple[object, ...], ObjectInfo] = {}  # unchanged file -> its answer

    def _headers(self) -> dict[str, str]:
        h = {"User-Agent": "mimicgrasp-client/0.1"}
        if self.api_key:
            h["X-API-Key"] = self.api_key
        return h

    @staticmethod
    def build_request(
        shape: ObjectLike | None = None,
        scale: float | None = None,
        *,
        mesh: str | None = None,
        size: Sequence[float] | None = None,
        radius: float | None = None,
        height: float | None = None,
        orientation: Sequence[float] | None = None,
        position: Sequence[float] = (0.0, 0.0),
        yaw: float = 0.0,
        finger_scale: FingerScale = 1.0,
        policy: str = "default",
        seed: int = 0,
        fps: int = 30,
        skeleton: str = "native",
        side: str = "right",
        root: str = "world",
        include_reference: bool = False,
        approach: str = "auto",
        candidates: int = 1,
        attempts: int = ATTEMPTS_DEFAULT,
    ) -> GraspRequest:
        """Every field of the request (docs/API.md "POST /grasp"), validated locally: a cheap
        mistake fails here, with the server's own message. The object: the paper's form
        ``("sphere", 0.75)``, or a sized one: ``("box", size=(0.05, 0.05, 0.12))``,
        ``("sphere", radius=0.03)``, ``("cylinder", radius=0.033, height=0.12)``, ``("capsule",
        radius=, height=)``, ``("ellipsoid", size=)``, in metres, with an optional ``orientation``
        (x, y, z, w); or an uploaded mesh, ``mesh=<id>`` (``scale``: a multiplier); or an
        ``ObjectRequest`` as ``shape``. ``position`` is the object's centre
        (x, y) on the table in metres, ``yaw`` its rotation about up in radians; ``side`` the
        hand ("right" or "left"), ``root`` "world" or "wrist" (a hand-local clip); ``approach``
        "auto", "top" or "side", ``candidates`` 1 to 8 and ``attempts`` 1 to 8, the rollouts
        while none holds (docs/API.md "Approaches")."""
        form = {"scale": scale, "size": size, "radius": radius, "height": height, "orientation": orientation}
        if is_mesh_path(shape):
            raise TypeError(
                f"a mesh file ({shape!s}) is uploaded by grasp(), not build_request(): use mesh=<id>"
            )
        if isinstance(shape, ObjectRequest):
            given = [k for k, v in form.items() if v is not None] + (["mesh"] if mesh else [])
            if given or tuple(position) != (0.0, 0.0) or yaw != 0.0:
                extra = ", ".join(given) or "position, yaw"
                raise TypeError(f"an ObjectRequest carries its own fields; do not also pass {extra}")
            obj: dict[str, Any] = shape.model_dump(mode="json", exclude_none=True)
        else:
            obj = {"position": _plain(position), "yaw": yaw}
            obj.update({k: v for k, v in (("shape", shape), ("mesh", mesh)) if v is not None})
            obj.update({k: _plain(v) for k, v in form.items() if v is not None})
        data = {
            "object": obj,
            "hand": {"finger_scale": _plain(finger_scale), "side": side},
            "policy": policy,
            "seed": seed,
            "fps": fps,
            "skeleton": skeleton,
            "root": root,
            "include_reference": include_reference,
            "approach": approach,
            "candidates": candidates,
            "attempts": attempts,
        }
        try:
            return GraspRequest.model_validate(data)
        except ValidationError as exc:
            detail, items = describe_errors(list(exc.errors()))
            raise LocalValidationError(
                422, {"title": "Invalid request", "status": 422, "detail": detail, "errors": items}, None
            ) from None

    def grasp_call(self, req: GraspRequest, accept: str) -> Call:
        return Call("POST", "/grasp", req.model_dump(mode="json", exclude_none=True), accept)

    @staticmethod
    def pending_upload(shape: ObjectLike | None, kw: dict[str, Any]) -> Upload | None:
        """For a mesh file given as ``shape``: its upload, taking ``size`` (the longest extent,
        metres), ``up`` and ``content_type`` out of ``kw``; None for any other object."""
        if not is_mesh_path(shape):
            return None
        assert not isinstance(shape, ObjectRequest) and shape is not None  # nosec B101 - mypy
        return upload_of(shape, kw.pop("size", None), kw.pop("up", None), kw.pop("content_type", None))

    def known(self, upload: Upload) -> ObjectInfo | None:
        """The answer of an earlier upload of the same unchanged file, if any."""
        key = upload.key()
        return None if key is None else self._known.get(key)

    def object_info(self, upload: Upload, response: httpx.Response) -> ObjectInfo:
        """Parse POST /objects' answer and remember the upload under its id."""
        info = ObjectInfo.model_validate_json(response.content)
        self._uploads[info.id] = upload
        key = upload.key()
        if key is not None:
            self._known[key] = info
        return info

    def reupload_for(self, exc: APIError, req: GraspRequest) -> Upload | None:
        """The upload to send again when a grasp's mesh is unknown to the replica that
        answered (404 of the wire's problem type UNKNOWN_OBJECT_PROBLEM) and this client
        sent it."""
        if exc.status != 404 or exc.problem.get("type") != UNKNOWN_OBJECT_PROBLEM or req.object.mesh is None:
            return None
        return self._uploads.get(req.object.mesh)

    @staticmethod
    def with_mesh(req: GraspRequest, mesh: str) -> GraspRequest:
        """The same request naming ``mesh`` (a re-upload's id: the same digest, unless the
        server's canonical form changed)."""
        return req.model_copy(update={"object": req.object.model_copy(update={"mesh": mesh})})

    def parse(self, response: httpx.Response) -> httpx.Response:
        """Raise the status family's exception for an error response."""
        if response.status_code < 400:
            return response
        try:
            problem = response.json()
            if not isinstance(problem, dict):
                problem = {"detail": str(problem)}
        except ValueError:
            problem = {"detail": response.text[:500] or response.reason_phrase}
        raise error_for(response.status_code, problem, response.headers.get("x-request-id"))

    def retry_delay(self, attempt: int, response: httpx.Response | None) -> float | None:
        """Seconds to wait before retry ``attempt`` (1-based), or None not to retry.
        ``response`` is None for a connection error."""
        if attempt > self.max_retries:
            return None
        if response is not None:
            # The server's word first: a diverged simulation is a 500 that the same request
            # meets again (x-should-retry: false); openai-python and Stainless SDKs read it too.
            hint = response.headers.get(C.SHOULD_RETRY_HEADER, "").strip().lower()
            if hint == "false" or (hint != "true" and response.status_code not in C.RETRY_STATUSES):
                return None
        backoff = min(C.BACKOFF_MAX_S, C.BACKOFF_BASE_S * 2 ** (attempt - 1))
        delay = backoff * (0.5 + 0.5 * self._rng.random())  # jitter
        if response is not None:
            hinted = _retry_after(response.headers.get("retry-after"))
            if hinted is not None:
                delay = min(hinted, C.RETRY_AFTER_CAP_S)
        return delay

    @staticmethod
    def result(response: httpx.Response) -> GraspResult:
        return GraspResult(
            GraspResponse.model_validate_json(response.content), response.headers.get("x-request-id")
        )

    @staticmethod
    def policy_list(response: httpx.Response) -> PolicyList:
        return PolicyList.model_validate_json(response.content)


def _plain(v: Any) -> Any:
    """Numbers as they are, sequences (tuples, numpy arrays) as nested lists."""
    if isinstance(v, (int, float, str)):
        return v
    return [_plain(x) for x in v]


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        return max(0.0, parsedate_to_datetime(value).timestamp() - time())
    except (TypeError, ValueError):
        return None
