"""The store of uploaded meshes (docs/DESIGN.md "Meshes", docs/DEPLOY.md "Mesh store"): a
content-addressed folder, ``<id>.npz`` per canonical mesh and its hulls, kept across
restarts, bounded in bytes with least-recently-used eviction (a file's mtime is its last
use, so the order survives a restart). Writes are atomic (a temporary file, then a
rename), so a crash or a refused upload leaves nothing half written. Replicas may share the
folder (one volume): a file another one wrote is taken up when asked for, and two writing
the same id write the same bytes.

In memory beside them, aliases: the id that one exact upload (its bytes, media type and
query) became, so that a repeat upload is answered without reading the mesh again.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
import uuid
from collections import OrderedDict
from pathlib import Path

from mimicgrasp.core import meshes
from mimicgrasp.core.errors import UnknownMeshError
from mimicgrasp.core.meshes import MeshAsset, MeshLimits

log = logging.getLogger("mimicgrasp.server")
_SUFFIX = ".npz"
MAX_ALIASES = 4096  # uploads remembered by their bytes (about 100 bytes each)


def upload_digest(data: bytes, media_type: str, size: float | None, up: str | None) -> str:
    """The name of one exact upload: its bytes and everything that shapes its mesh."""
    h = hashlib.sha256(f"{media_type}|{size!r}|{up!r}|".encode())
    h.update(data)
    return h.hexdigest()[:40]


class MeshStore:
    """``<folder>/<id>.npz`` files, at most ``max_bytes`` of them in all. Thread-safe."""

    def __init__(self, folder: Path, max_bytes: int) -> None:
        self.folder, self.max_bytes = folder, max_bytes
        folder.mkdir(parents=True, exist_ok=True)
        self._aliases: OrderedDict[str, str] = OrderedDict()
        self._lock = threading.Lock()
        self._sizes: OrderedDict[str, int] = OrderedDict()  # least recently used first
        for tmp in folder.glob(".tmp-*"):  # a write that a crash interrupted
            tmp.unlink(missing_ok=True)
        found = []
        for path in folder.glob(f"*{_SUFFIX}"):
            ident = path.name[: -len(_SUFFIX)]
            if meshes.valid_id(ident):
                st = path.stat()
                found.append((st.st_mtime_ns, ident, st.st_size))
        for _, ident, size in sorted(found):
            self._sizes[ident] = size
        self.bytes = sum(self._sizes.values())
        self._evict()

    def __len__(self) -> int:
        return len(self._sizes)

    def __contains__(self, ident: str) -> bool:
        with self._lock:
            return ident in self._sizes or self._adopt(ident)

    def _path(self, ident: str) -> Path:
        return self.folder / f"{ident}{_SUFFIX}"

    def use(self, ident: str) -> bool:
        """Whether ``ident`` is held; if so it is now the most recently used."""
        with self._lock:
            if ident not in self._sizes and not self._adopt(ident):
                return False
            self._sizes.move_to_end(ident)
        try:
            os.utime(self._path(ident))
        except OSError:
            self._drop(ident)
            return False
        return True

    def _adopt(self, ident: str) -> bool:
        """(Under the lock.) A file of ``ident`` that another replica sharing the folder
        wrote: counted here from now on."""
        if not meshes.valid_id(ident):
            return False
        try:
            size = self._path(ident).stat().st_size
        except OSError:
            return False
        self._sizes[ident] = size
        self.bytes += size
        self._evict()
        return ident in self._sizes

    def get(self, ident: str) -> MeshAsset | None:
        """The stored asset (now the most recently used), or None where it is not held or
        its file no longer reads (then it is dropped)."""
        with self._lock:
            if ident not in self._sizes and not self._adopt(ident):
                return None
            self._sizes.move_to_end(ident)
        path = self._path(ident)
        try:
            asset = MeshAsset.from_bytes(path.read_bytes())
            os.utime(path)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("stored mesh %s unreadable, dropped: %s", ident, exc)
            self._drop(ident)
            return None
        return asset if asset.id == ident else None

    def put(self, asset: MeshAsset) -> bool:
        """Keep ``asset``; False if it was already held (then only its use is recorded)."""
        with self._lock:
            if asset.id in self._sizes:
                self._sizes.move_to_end(asset.id)
                known = True
            else:
                known = False
        if known:
            os.utime(self._path(asset.id))
            return False
        data = asset.to_bytes()
        _write_atomic(self._path(asset.id), data)
        with self._lock:
            self._sizes[asset.id] = len(data)
            self.bytes += len(data)
            self._evict()
        return True

    def alias(self, digest: str) -> str | None:
        """The id an upload of this digest became, where that mesh is still held."""
        with self._lock:
            ident = self._aliases.get(digest)
            if ident is None or ident not in self._sizes:
                return None
            self._aliases.move_to_end(digest)
            return ident

    def set_alias(self, digest: str, ident: str) -> None:
        with self._lock:
            self._aliases[digest] = ident
            while len(self._aliases) > MAX_ALIASES:
                self._aliases.popitem(last=False)

    def _evict(self) -> None:
        """(Under the lock.) Least recently used first, until within the bound; the newest
        entry stays even if it alone is larger than the bound."""
        while self.bytes > self.max_bytes and len(self._sizes) > 1:
            ident, size = self._sizes.popitem(last=False)
            self.bytes -= size
            self._path(ident).unlink(missing_ok=True)
            log.info("mesh %s evicted (store over %d bytes)", ident, self.max_bytes)

    def _drop(self, ident: str) -> None:
        with self._lock:
            size = self._sizes.pop(ident, None)
            if size is not None:
                self.bytes -= size
        self._path(ident).unlink(missing_ok=True)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.parent / f".tmp-{uuid.uuid4().hex}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    # A later mtime than any file before it: the LRU order, even within one clock tick.
    now = time.time_ns()
    os.utime(path, ns=(now, now))


def upload(
    store: MeshStore, data: bytes, media_type: str, size: float | None, up: str | None, limits: MeshLimits
) -> tuple[MeshAsset, bool]:
    """One upload (in a worker thread): the asset and whether it is new to this store. A
    repeat of the same bytes is answered from the alias; the same canonical mesh from the
    store without decomposing it again; a bad upload raises before anything is written."""
    digest = upload_digest(data, media_type, size, up)
    ident = store.alias(digest)
    if ident is not None and store.use(ident):
        try:
            return meshes.REGISTRY.get(ident), False  # from memory, else from the store
        except UnknownMeshError:
            pass  # its file went since: read the upload again
    asset = meshes.load(data, media_type, size, up, limits, known=store.get)
    created = store.put(asset)
    store.set_alias(digest, asset.id)
    meshes.REGISTRY.put(asset)
    return asset, created
