"""What the sync and async clients share: request building (validated locally with the
wire models), response parsing, status-to-exception mapping and the retry decision. The
I/O halves in ``_sync`` and ``_async`` only send and sleep."""

from __future__ import annotations

import os
import random
from collections.abc import Sequence
from dataclasses import dataclass
from email.utils import parsedate_to_datetime
from time import time
from typing import Any

import httpx
from pydantic import ValidationError

from mimicgrasp.wire import (
    Frames,
    GraspRequest,
    GraspResponse,
    Metrics,
    ObjectRequest,
    PolicyList,
    describe_errors,
)

from . import _constants as C
from .errors import LocalValidationError, error_for

JSON = "application/json"
GLB = "model/gltf-binary"
FingerScale = float | Sequence[float] | Sequence[Sequence[float]]
# What ``grasp`` takes as its object: a shape's name (with scale or its size keywords), or a
# whole ``Object`` (``mimicgrasp.wire.ObjectRequest``).
ObjectLike = str | ObjectRequest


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

    def _headers(self) -> dict[str, str]:
        h = {"User-Agent": "mimicgrasp-client/0.1"}
        if self.api_key:
            h["X-API-Key"] = self.api_key
        return h

    @staticmethod
    def build_request(
        shape: ObjectLike,
        scale: float | None = None,
        *,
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
    ) -> GraspRequest:
        """Every field of the request (docs/API.md "POST /grasp"), validated locally: a cheap
        mistake fails here, with the server's own message. The object: the paper's form
        ``("sphere", 0.75)``, or a sized one: ``("box", size=(0.05, 0.05, 0.12))``,
        ``("sphere", radius=0.03)``, ``("cylinder", radius=0.033, height=0.12)``, ``("capsule",
        radius=, height=)``, ``("ellipsoid", size=)``, in metres, with an optional ``orientation``
        (x, y, z, w); or an ``ObjectRequest`` as ``shape``. ``position`` is the object's centre
        (x, y) on the table in metres, ``yaw`` its rotation about up in radians; ``side`` the
        hand ("right" or "left"), ``root`` "world" or "wrist" (a hand-local clip); ``approach``
        "auto", "top" or "side" and ``candidates`` 1 to 8 (docs/API.md "Approaches")."""
        form = {"scale": scale, "size": size, "radius": radius, "height": height, "orientation": orientation}
        if isinstance(shape, ObjectRequest):
            given = [k for k, v in form.items() if v is not None]
            if given or tuple(position) != (0.0, 0.0) or yaw != 0.0:
                extra = ", ".join(given) or "position, yaw"
                raise TypeError(f"an ObjectRequest carries its own fields; do not also pass {extra}")
            obj: dict[str, Any] = shape.model_dump(mode="json", exclude_none=True)
        else:
            obj = {"shape": shape, "position": _plain(position), "yaw": yaw}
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
        }
        try:
            return GraspRequest.model_validate(data)
        except ValidationError as exc:
            detail, items = describe_errors(list(exc.errors()))
            raise LocalValidationError(
                422, {"title": "Invalid request", "status": 422, "detail": detail, "errors": items}, None
            ) from None

    def grasp_call(self, req: GraspRequest, accept: str) -> Call:
        return Call("POST", "/grasp", req.model_dump(mode="json"), accept)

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
