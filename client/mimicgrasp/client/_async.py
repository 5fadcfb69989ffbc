"""The asynchronous client: I/O only; everything else is in ``_base``."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx

from mimicgrasp.wire import GraspRequest, ObjectInfo, PolicyList

from . import _constants as C
from ._base import GLB, JSON, BaseClient, Call, GraspResult, MeshSource, ObjectLike, Upload, upload_of
from .errors import ConnectionFailed, MimicGraspClientError, NotFound, Overloaded


class AsyncGraspClient(BaseClient):
    """``async with AsyncGraspClient() as c: await c.grasp("sphere", 0.75)``."""

    def __init__(
        self, base_url: str | None = None, *, transport: httpx.AsyncBaseTransport | None = None, **kw: Any
    ) -> None:
        super().__init__(base_url, **kw)
        self._http = httpx.AsyncClient(
            base_url=self.base_url, timeout=self.timeout, headers=self._headers(), transport=transport
        )

    async def __aenter__(self) -> AsyncGraspClient:
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, call: Call) -> httpx.Response:
        attempt = 0
        while True:
            attempt += 1
            try:
                response = await self._http.request(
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
                await asyncio.sleep(delay)
                continue
            delay = self.retry_delay(attempt, response) if response.status_code >= 400 else None
            if delay is None:
                return self.parse(response)
            await asyncio.sleep(delay)

    async def grasp(
        self, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any
    ) -> GraspResult:
        """As ``GraspClient.grasp``: a shape, a mesh file (uploaded first) or ``mesh=<id>``."""
        return self.result(await self._grasp(await self._request(shape, scale, kw), JSON))

    async def grasp_glb(
        self, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any
    ) -> bytes:
        return (await self._grasp(await self._request(shape, scale, kw), GLB)).content

    async def save_glb(
        self, path: str | Path, shape: ObjectLike | None = None, scale: float | None = None, **kw: Any
    ) -> Path:
        target = Path(path)
        target.write_bytes(await self.grasp_glb(shape, scale, **kw))
        return target

    async def upload(
        self,
        source: MeshSource,
        size: float | None = None,
        up: str | None = None,
        content_type: str | None = None,
    ) -> ObjectInfo:
        """POST /objects (see ``GraspClient.upload``)."""
        return await self._upload(upload_of(source, size, up, content_type))

    async def get_object(self, mesh: str) -> ObjectInfo:
        """GET /objects/{id}: an uploaded mesh, as this replica holds it."""
        return ObjectInfo.model_validate_json((await self._send(Call("GET", f"/objects/{mesh}"))).content)

    async def upload_once(self, upload: Upload) -> ObjectInfo:
        """Upload unless this client already sent the same unchanged file (see the sync one)."""
        return self.known(upload) or await self._upload(upload)

    async def _upload(self, upload: Upload) -> ObjectInfo:
        return self.object_info(upload, await self._send(upload.call()))

    async def _request(
        self, shape: ObjectLike | None, scale: float | None, kw: dict[str, Any]
    ) -> GraspRequest:
        upload = self.pending_upload(shape, kw)
        if upload is None:
            return self.build_request(shape, scale, **kw)
        return self.build_request(None, scale, mesh=(await self.upload_once(upload)).id, **kw)

    async def _grasp(self, req: GraspRequest, accept: str) -> httpx.Response:
        try:
            return await self._send(self.grasp_call(req, accept))
        except NotFound as exc:
            upload = self.reupload_for(exc, req)
            if upload is None:
                raise
        info = await self._upload(upload)  # a replica without the mesh: send it there, once
        return await self._send(self.grasp_call(self.with_mesh(req, info.id), accept))

    async def grasp_request(self, req: GraspRequest) -> GraspResult:
        """One grasp as JSON, for a request built with ``build_request``."""
        return self.result(await self._grasp(req, JSON))

    async def grasp_request_glb(self, req: GraspRequest) -> bytes:
        """One grasp as an animated GLB, for a request built with ``build_request``."""
        return (await self._grasp(req, GLB)).content

    async def grasp_many(
        self, requests: Sequence[GraspRequest], concurrency: int = C.DEFAULT_CONCURRENCY
    ) -> list[GraspResult | MimicGraspClientError]:
        sem = asyncio.Semaphore(max(1, concurrency))

        async def one(req: GraspRequest) -> GraspResult | MimicGraspClientError:
            async with sem:
                try:
                    return await self.grasp_request(req)
                except MimicGraspClientError as exc:
                    return exc

        return list(await asyncio.gather(*(one(r) for r in requests)))

    async def policies(self) -> PolicyList:
        return self.policy_list(await self._send(Call("GET", "/policies")))

    async def health(self) -> dict[str, Any]:
        """The server's readiness: {"status": "ready" | "not ready", "policies": [...]}."""
        try:
            out: dict[str, Any] = (await self._send(Call("GET", "/readyz"))).json()
        except Overloaded as exc:  # 503: alive but not ready
            return exc.problem
        return out
