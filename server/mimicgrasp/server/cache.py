"""The one response cache: serialised grasps, keyed canonically, bounded in bytes; and the
single flight that lets cold requests of the same grasp share its rollouts.

The key is a digest of the format, the policy file's sha256 and the canonical request
(``canonical``). The canonical request is also what is simulated, so an answer is a pure
function of its key (docs/API.md "Caching"). Identical cold requests share one answer; those
that differ only in format or presentation (``PRESENTATION_FIELDS``: a GLB and a JSON of one
grasp, as the viewer asks for) share its rollouts (``simulation_key``)."""

from __future__ import annotations

import asyncio
import hashlib
import threading
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from typing import Any, Generic, TypeVar

import orjson
from pydantic import ValidationError

from mimicgrasp.wire import GraspRequest

T = TypeVar("T")

# Floats are rounded to this many decimals in the canonical request: 1 nm for positions,
# 1e-9 rad, 1e-9 of lambda; 0.7500000000000001 is 0.75 and -0.0 is 0.0.
DECIMALS = 9


def _canon(value: Any) -> Any:
    kind = type(value)  # (exact types: this runs on every cache hit)
    if kind is float:
        return round(value, DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    if kind is dict:
        return {k: _canon(v) for k, v in value.items()}
    if kind is list or kind is tuple:
        return [_canon(v) for v in value]
    return value


def canonical(req: GraspRequest) -> GraspRequest:
    """The request that is simulated and keyed: ``req`` with its floats rounded. A value
    that rounding takes past its field's bound (``yaw`` near pi rounds past pi) becomes the
    bound itself, so every value that rounds alike is simulated alike."""
    data = _canon(req.model_dump(mode="json"))
    for _ in range(2):
        obj = {**data["object"], "position": tuple(data["object"]["position"])}  # (strict: a tuple)
        try:
            return GraspRequest.model_validate({**data, "object": obj})
        except ValidationError as exc:
            for error in exc.errors():
                _clamp(data, error)
    raise ValueError(f"no canonical form for {req!r}")  # (a valid request always has one)


def _clamp(data: Any, error: Any) -> None:
    *parents, last = error["loc"]
    for part in parents:
        data = data[part]
    bound = next((error["ctx"][k] for k in ("le", "ge") if k in error.get("ctx", {})), None)
    if bound is None:
        raise ValueError(f"rounding broke {error['loc']}: {error['msg']}")
    data[last] = float(bound)


def _digest(kind: str, policy_sha256: str, fields: dict[str, Any]) -> str:
    """sha256 of ``kind``, the policy and the canonical ``fields`` of a request."""
    canon = orjson.dumps(_canon(fields), option=orjson.OPT_SORT_KEYS)
    return hashlib.sha256(b"%s|%s|%s" % (kind.encode(), policy_sha256.encode(), canon)).hexdigest()


def cache_key(req: GraspRequest, policy_sha256: str, mime: str) -> str:
    """The key of ``req``'s canonical form (``canonical``: the same key for ``req`` and for
    ``canonical(req)``), its format and policy."""
    return f"{_digest(mime, policy_sha256, req.model_dump(mode='json'))}:{mime}"


# The request's fields that its rollouts read (service.simulate, service.approaches); the
# others only shape the answer (its frames, bone names, root, the reference clip), so the
# answers that differ only in them, in any format, are serialised from the same rollouts.
SIMULATED_FIELDS = frozenset({"object", "hand", "policy", "seed", "approach", "candidates", "attempts"})
PRESENTATION_FIELDS = frozenset({"fps", "include_reference", "skeleton", "root"})


def simulation_key(req: GraspRequest, policy_sha256: str) -> str:
    """The key of the rollouts ``req`` is answered from: its canonical simulated fields and
    the policy (``SIMULATED_FIELDS``), whatever its format and presentation."""
    return _digest("simulation", policy_sha256, req.model_dump(mode="json", include=set(SIMULATED_FIELDS)))


def mime_of(key: str) -> str:
    """The media type a key was made for."""
    return key.split(":", 1)[1]


def grasp_headers(key: str, mime: str | None) -> list[tuple[bytes, bytes]]:
    """The headers of a grasp answer (a 304 has no Content-Type): from its key, so that a hit
    and the route that filled it answer the same."""
    out = [
        (b"etag", etag_of(key).encode()),
        (b"vary", b"Accept"),
        (b"cache-control", b"public, max-age=3600"),
    ]
    return out if mime is None else [(b"content-type", mime.encode()), *out]


def etag_of(key: str) -> str:
    return f'"{key[:32]}"'


# What an entry costs beyond its body (key, dict slot, bytes header), for the byte bound.
ENTRY_OVERHEAD = 200


class ResponseCache:
    """An LRU of response bodies bounded in bytes (bodies plus ``ENTRY_OVERHEAD`` each); a
    body larger than the whole bound is not kept. Thread-safe."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self._data: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._data)

    def get(self, key: str) -> bytes | None:
        with self._lock:
            body = self._data.get(key)
            if body is not None:
                self._data.move_to_end(key)
            return body

    def put(self, key: str, body: bytes) -> None:
        cost = len(body) + ENTRY_OVERHEAD
        if cost > self.max_bytes:
            return
        with self._lock:
            old = self._data.pop(key, None)
            if old is not None:
                self.bytes -= len(old) + ENTRY_OVERHEAD
            self._data[key] = body
            self.bytes += cost
            while self.bytes > self.max_bytes:
                _, evicted = self._data.popitem(last=False)
                self.bytes -= len(evicted) + ENTRY_OVERHEAD


class SingleFlight(Generic[T]):
    """One computation per key in flight: the first caller starts it, later callers with
    the same key await the same result (or the same exception). The computation runs as
    its own task, so a caller that goes away does not cancel it for the others."""

    def __init__(self) -> None:
        self._running: dict[str, asyncio.Future[T]] = {}

    def __len__(self) -> int:
        return len(self._running)

    def joining(self, key: str) -> asyncio.Future[T] | None:
        return self._running.get(key)

    async def run(self, key: str, compute: Callable[[], Awaitable[T]]) -> T:
        task = self._running.get(key)
        if task is None:
            task = asyncio.ensure_future(compute())
            self._running[key] = task
            task.add_done_callback(self._done(key))
        return await asyncio.shield(task)

    def _done(self, key: str) -> Callable[[asyncio.Future[T]], None]:
        def done(task: asyncio.Future[T]) -> None:
            self._running.pop(key, None)
            if not task.cancelled():
                task.exception()  # retrieved: every waiter may have gone

        return done
