"""The synchronous client: I/O only; everything else is in ``_base``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx

from mimicgrasp.wire import GraspRequest, ObjectInfo, PolicyList

from . import _constants as C
from ._base import GLB, JSON, BaseClient, Call, GraspResult, MeshSource, ObjectLike, Upload, upload_of
from .errors import ConnectionFailed, MimicGraspClientError, NotFound, Overloaded


class GraspClient(BaseClient):
    """``with GraspClient() as c: c.grasp("sphere", 0.75)``."""

    def __init__(
        self, base_url: str | None = None, *, transport: httpx.BaseTransport | None = None, **kw: Any
    ) -> None:
        super().__init__(base_url, **kw)
        self._http = httpx.Client(
            base_url=self.base_url, timeout=self.timeout, headers=self._headers(), transport=transport
        )

    def __enter__(self) -> GraspClient:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: Call) -> httpx.Response:
        attempt = 0
        while True:
            attempt += 1
            try:
                response = self._http.request(
                    call.method,
                    call.path,
                    json=call.json,
                    content=call.content,
                    params=call.params,
                    headers=call.headers(),
                )
            except httpx.TransportError as exc:
                delay = self.retry_delay(attempt, None)
                if delay is None:
                    raise ConnectionFailed(f"cannot reach {self.base_url}: {exc}") from exc
                time.sleep(delay)
                continue
            delay = self.retry_delay(attempt, response) if response.status_code >= 400 else None
            if delay is None:
                return self.parse(response)
            time.sleep(delay)

    def grasp(self, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any) -> GraspResult:
        """One grasp as JSON (see ``BaseClient.build_request`` for the keywords). ``shape`` may
        be a mesh file (.glb, .obj, .stl), uploaded first with ``size`` (its longest extent,
        metres) and ``up`` ("y" or "z"); ``mesh=<id>`` names an uploaded one."""
        return self.result(self._grasp(self._request(shape, scale, kw), JSON))

    def grasp_glb(self, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any) -> bytes:
        """One grasp as an animated GLB."""
        return self._grasp(self._request(shape, scale, kw), GLB).content

    def save_glb(
        self, path: str | Path, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any
    ) -> Path:
        target = Path(path)
        target.write_bytes(self.grasp_glb(shape, scale, **kw))
        return target

    def upload(
        self,
        source: MeshSource,
        size: float | None = None,
        up: str | None = None,
        content_type: str | None = None,
    ) -> ObjectInfo:
        """POST /objects: a mesh file's path (the suffix gives its type) or its bytes (with
        ``content_type``); ``size``: its longest extent after scaling, metres; ``up``: "y" or
        "z". The answer's ``id`` names it in ``grasp(mesh=...)``."""
        return self._upload(upload_of(source, size, up, content_type))

    def get_object(self, mesh: str) -> ObjectInfo:
        """GET /objects/{id}: an uploaded mesh, as this replica holds it."""
        return ObjectInfo.model_validate_json(self._send(Call("GET", f"/objects/{mesh}")).content)

    def upload_once(self, upload: Upload) -> ObjectInfo:
        """Upload unless this client already sent the same unchanged file with the same
        parameters (a replica that lacks it later answers 404, and ``grasp`` sends it again)."""
        return self.known(upload) or self._upload(upload)

    def _upload(self, upload: Upload) -> ObjectInfo:
        return self.object_info(upload, self._send(upload.call()))

    def _request(self, shape: ObjectLike | None, scale: float | None, kw: dict[str, Any]) -> GraspRequest:
        upload = self.pending_upload(shape, kw)
        if upload is None:
            return self.build_request(shape, scale, **kw)
        return self.build_request(None, scale, mesh=self.upload_once(upload).id, **kw)

    def _grasp(self, req: GraspRequest, accept: str) -> httpx.Response:
        try:
            return self._send(self.grasp_call(req, accept))
        except NotFound as exc:
            upload = self.reupload_for(exc, req)
            if upload is None:
                raise
        info = self._upload(upload)  # a replica without the mesh: send it there, once
        return self._send(self.grasp_call(self.with_mesh(req, info.id), accept))

    def grasp_request(self, req: GraspRequest) -> GraspResult:
        """One grasp as JSON, for a request built with ``build_request``."""
        return self.result(self._grasp(req, JSON))

    def grasp_request_glb(self, req: GraspRequest) -> bytes:
        """One grasp as an animated GLB, for a request built with ``build_request``."""
        return self._grasp(req, GLB).content

    def grasp_many(
        self, requests: Sequence[GraspRequest], concurrency: int = C.DEFAULT_CONCURRENCY
    ) -> list[GraspResult | MimicGraspClientError]:
        """Bounded, order-preserving; a failed item is its exception, the others still arrive."""

        def one(req: GraspRequest) -> GraspResult | MimicGraspClientError:
            try:
                return self.grasp_request(req)
            except MimicGraspClientError as exc:
                return exc

        with ThreadPoolExecutor(max(1, concurrency)) as pool:
            return list(pool.map(one, requests))

    def policies(self) -> PolicyList:
        return self.policy_list(self._send(Call("GET", "/policies")))

    def health(self) -> dict[str, Any]:
        """The server's readiness: {"status": "ready" | "not ready", "policies": [...]}."""
        try:
            out: dict[str, Any] = self._send(Call("GET", "/readyz")).json()
        except Overloaded as exc:  # 503: alive but not ready
            return exc.problem
        return out
