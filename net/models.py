"""Model delivery: a publisher or relay serves model files; a receiver fetches, checks and caches.

A receiver that lacks the model a stream names asks the model service (a
ROUTER socket; the HEADER's info map gives its port, on the host of the
broadcast endpoint) for the model file chunk by chunk, checks the file's
SHA-256 trailer and that its first 16 bytes are the id the stream names, then
reads it as a model (every check of spec/model.md, this reader's limits
included), and only then moves it into its cache folder as ``<model_id>.fcm``.
A file that fails a check is never written under that name.

The cache is bounded (spec/model.md, "Limits"): a model larger than
``MAX_MODEL_BYTES`` is refused from the first reply, before more is fetched; the
folder holds at most ``MODEL_CACHE_DISK_BYTES`` and the memory cache at most
``MODEL_CACHE_MEMORY_BYTES``, the least recently used model evicted first; and a model
that failed its checks is remembered by id (``MAX_BAD_MODELS`` of them), so it is not
fetched and parsed again at every stream header: for good if its hash held (the id
names that content, so it can never pass), else for ``BAD_MODEL_RETRY_S`` seconds.

What a publisher serves (``served_model``): a full model file is 43 MB for 100 GRID
clips, its codec model (``facecast compact``) 3.3 MB and decodes the same streams, so a
publisher serves the codec model, made once and kept beside the model as
``MODEL.codec.fcm`` (checked against the full model's id, rebuilt when it names another),
and the streams it sends name the codec model's id. A model whose streams the codec
model cannot decode (one with segments) is served whole.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import zmq

from facecast.errors import ModelError, ModelFileError
from facecast.files import atomic_path, read_regular
from facecast.model.compact import CODEC_SUFFIX, codec_model_path
from facecast.model.modelfile import MAX_MODEL_BYTES
from facecast.net import wire
from facecast.net.sockets import MAX_REPLY_FRAME, Curve, NetError, configure

__all__ = ["ModelCache", "ModelFetchError", "default_cache_dir", "verify_model_bytes",
           "answer_request", "fetch_model", "CHUNK_BYTES", "MAX_MODEL_BYTES",
           "MODEL_CACHE_DISK_BYTES", "MODEL_CACHE_MEMORY_BYTES", "MAX_BAD_MODELS",
           "BAD_MODEL_RETRY_S", "CODEC_SUFFIX", "ServedModel", "codec_model_path", "served_model"]

CHUNK_BYTES = 256 * 1024
MODEL_CACHE_DISK_BYTES = 1 << 30        # the cache folder's models, in all (8 of the largest)
MODEL_CACHE_MEMORY_BYTES = 256 << 20    # models held in memory by one cache, in all
MAX_BAD_MODELS = 4096                   # ids remembered as refused, the oldest forgotten first
MODEL_SNDHWM = 16               # replies queued for one downstream peer (each up to 1 MiB)
BAD_MODEL_RETRY_S = 60.0                # a model that arrived corrupt may be fetched again after this
STALE_PART_S = 3600.0                   # a temporary file left this long by a crashed writer is removed

_ID = re.compile(r"[0-9a-f]{32}\Z")
_CACHED = re.compile(r"[0-9a-f]{32}\.fcm\Z")


class ModelFetchError(NetError):
    """A model could not be fetched, or what arrived is not the model asked for."""


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "facecast" / "models"


def verify_model_bytes(data: bytes, model_id: str, where: str) -> None:
    """A model file's bytes must end in their own SHA-256, whose first 16 bytes are ``model_id``."""
    if len(data) < 64:
        raise ModelFetchError(f"{where}: {len(data)} bytes is no model file")
    if len(data) > MAX_MODEL_BYTES:
        raise ModelFetchError(f"{where}: {len(data):,} bytes exceeds this receiver's limit "
                              f"(MAX_MODEL_BYTES = {MAX_MODEL_BYTES:,})")
    digest = hashlib.sha256(memoryview(data)[:-32]).digest()
    if digest != bytes(data[-32:]):
        raise ModelFetchError(f"{where}: content hash mismatch: the model arrived corrupt")
    if digest[:16].hex() != model_id:
        raise ModelFetchError(f"{where}: the file is model {digest[:16].hex()}, not {model_id} "
                              "as the stream names")


class ModelCache:
    """A folder of model files named by id, and a memory cache of them, both bounded.

    Every file entering the folder has been hash-checked and read as a model. ``read``
    gives a model's bytes (for a model service), ``load`` the model itself (for a
    player); both touch the model, so the least recently used one is evicted first."""

    def __init__(self, folder: str | os.PathLike | None = None,
                 disk_bytes: int = MODEL_CACHE_DISK_BYTES,
                 memory_bytes: int = MODEL_CACHE_MEMORY_BYTES, check_contents: bool = True):
        self.folder = Path(folder) if folder is not None else default_cache_dir()
        self.disk_bytes = disk_bytes
        self.memory_bytes = memory_bytes
        self.check_contents = check_contents
        self._lock = threading.RLock()
        self._memory: OrderedDict[tuple[str, str], tuple[object, int]] = OrderedDict()
        self._memory_used = 0
        self._bad: OrderedDict[str, tuple[str, float | None]] = OrderedDict()  # id -> (why, retry at)
        self.stats = {"stored": 0, "evicted_disk": 0, "evicted_memory": 0, "refused": 0}

    def path(self, model_id: str) -> Path:
        return self.folder / f"{model_id}.fcm"

    # ------------------------------------------------------------ refused models

    def bad(self, model_id: str) -> str | None:
        """Why ``model_id`` was refused, if it was and is still remembered; else None."""
        with self._lock:
            entry = self._bad.get(model_id)
            if entry is None:
                return None
            why, retry_at = entry
            if retry_at is not None and time.monotonic() >= retry_at:
                del self._bad[model_id]
                return None
            return why

    def mark_bad(self, model_id: str, why: str, for_good: bool = True) -> None:
        """Remember ``model_id`` as refused (for good, or for BAD_MODEL_RETRY_S), and drop
        it from memory and from the folder."""
        with self._lock:
            self._bad.pop(model_id, None)
            self._bad[model_id] = (why, None if for_good else time.monotonic() + BAD_MODEL_RETRY_S)
            while len(self._bad) > MAX_BAD_MODELS:
                self._bad.popitem(last=False)
            for kind in ("bytes", "model"):
                self._forget((kind, model_id))
            self.stats["refused"] += 1
        try:
            os.unlink(self.path(model_id))
        except OSError:
            pass

    # ------------------------------------------------------------ the folder

    def has(self, model_id: str) -> bool:
        """A model file for ``model_id`` is in the folder (a regular file, not a symlink)
        and the id is not one refused."""
        if self.bad(model_id) is not None:
            return False
        try:
            return stat.S_ISREG(os.lstat(self.path(model_id)).st_mode)
        except OSError:
            return False

    def store(self, model_id: str, data: bytes) -> Path:
        """Check ``data`` (hash, id, and as a model), then move it into the folder as
        ``<model_id>.fcm``; ModelFetchError, and the id remembered as bad, if a check fails."""
        where = f"model {model_id}"
        if not _ID.match(model_id):
            raise ModelFetchError(f"{where}: not a model id (32 lowercase hex digits)")
        try:
            verify_model_bytes(data, model_id, where)
        except ModelFetchError as exc:
            if not self.has(model_id):      # (a copy already here that passed stays in use)
                self.mark_bad(model_id, str(exc), for_good=False)   # another server may send it whole
            raise
        target = self.path(model_id)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(target, mode=0o644) as tmp:
                fd = os.open(tmp, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0))
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                if self.check_contents:
                    self._check_model(tmp, model_id)
        except ModelFetchError:
            raise
        except OSError as exc:
            raise ModelFetchError(f"{self.folder}: cannot write the model cache: {exc}") from None
        self.stats["stored"] += 1
        self._remember(("bytes", model_id), bytes(data), len(data))
        self._evict_disk(keep=target)
        return target

    def _check_model(self, file: Path, model_id: str) -> None:
        from facecast.model.modelio import load_model
        try:
            load_model(file)
        except ModelFileError as exc:
            why = str(exc).replace(str(file), f"model {model_id}")
            self.mark_bad(model_id, why, for_good=True)      # the hash held: it is this content
            raise ModelFetchError(why) from None

    def read(self, model_id: str) -> bytes | None:
        """The bytes of a cached model (memory first), or None if it is not cached."""
        if self.bad(model_id) is not None:
            return None
        hit = self._recall(("bytes", model_id))
        if hit is not None:
            self._touch(model_id)
            return hit
        if not self.has(model_id):
            return None
        try:
            data = read_regular(self.path(model_id), MAX_MODEL_BYTES, "MAX_MODEL_BYTES")
        except OSError:
            return None
        self._touch(model_id)
        self._remember(("bytes", model_id), data, len(data))
        return data

    def load(self, model_id: str):
        """The cached model ``model_id`` as a Model (memory first); None if it is not cached;
        ModelFetchError, the file deleted and the id remembered, if it fails its checks."""
        from facecast.model.modelio import load_model

        if self.bad(model_id) is not None:
            raise ModelFetchError(f"model {model_id}: refused before: {self.bad(model_id)}")
        hit = self._recall(("model", model_id))
        if hit is not None:
            self._touch(model_id)
            return hit
        if not self.has(model_id):
            return None
        path = self.path(model_id)
        try:
            model = load_model(path)
            if model.model_id != model_id:
                raise ModelFileError(f"{path}: is model {model.model_id}, not {model_id}")
        except ModelFileError as exc:
            self.mark_bad(model_id, str(exc), for_good=True)
            raise ModelFetchError(str(exc)) from None
        self._touch(model_id)
        self._remember(("model", model_id), model, os.path.getsize(path))
        return model

    def _touch(self, model_id: str) -> None:
        try:
            os.utime(self.path(model_id))       # the folder's eviction order is by mtime
        except OSError:
            pass

    def _evict_disk(self, keep: Path | None = None) -> None:
        """Delete the least recently used models until the folder holds at most
        ``disk_bytes``, and temporary files left behind by crashed writers."""
        entries, now = [], time.time()
        try:
            with os.scandir(self.folder) as it:
                for e in it:
                    try:
                        st = e.stat(follow_symlinks=False)
                    except OSError:
                        continue
                    if not stat.S_ISREG(st.st_mode):
                        continue
                    if e.name.startswith(".") and e.name.endswith(".part"):
                        if now - st.st_mtime > STALE_PART_S:
                            _unlink(e.path)
                    elif _CACHED.match(e.name):
                        entries.append((st.st_mtime, e.name, st.st_size))
        except OSError:
            return
        used = sum(size for _, _, size in entries)
        for _, name, size in sorted(entries):
            if used <= self.disk_bytes:
                break
            if keep is not None and name == keep.name:
                continue
            if _unlink(os.path.join(self.folder, name)):
                used -= size
                self.stats["evicted_disk"] += 1
                with self._lock:
                    for kind in ("bytes", "model"):
                        self._forget((kind, name[:32]))

    # ------------------------------------------------------------ memory

    def _recall(self, key):
        with self._lock:
            entry = self._memory.get(key)
            if entry is None:
                return None
            self._memory.move_to_end(key)
            return entry[0]

    def _remember(self, key, value, cost: int) -> None:
        with self._lock:
            self._forget(key)
            if cost > self.memory_bytes:
                return
            self._memory[key] = (value, cost)
            self._memory_used += cost
            while self._memory_used > self.memory_bytes:
                _, (_, old) = self._memory.popitem(last=False)
                self._memory_used -= old
                self.stats["evicted_memory"] += 1

    def _forget(self, key) -> None:
        with self._lock:
            entry = self._memory.pop(key, None)
            if entry is not None:
                self._memory_used -= entry[1]

    @property
    def memory_used(self) -> int:
        return self._memory_used


def _unlink(path) -> bool:
    try:
        os.unlink(path)
        return True
    except OSError:
        return False


def answer_request(frames: list[bytes], lookup) -> list[bytes]:
    """The reply frames to one request's frames; ``lookup(model_id) -> bytes | None``."""
    try:
        if len(frames) != 1:
            raise wire.WireError(f"model request: {len(frames)} frames, expected 1")
        req = wire.ModelRequest.from_bytes(bytes(frames[0]))
    except wire.WireError:
        return [wire.ModelReply(wire.BAD_REQUEST, 0, 0).to_bytes(), b""]
    data = lookup(req.model_id)
    if data is None:
        return [wire.ModelReply(wire.UNKNOWN_MODEL, 0, 0).to_bytes(), b""]
    if req.offset > len(data):
        return [wire.ModelReply(wire.BAD_REQUEST, len(data), req.offset).to_bytes(), b""]
    chunk = data[req.offset:req.offset + req.length]
    return [wire.ModelReply(wire.OK, len(data), req.offset).to_bytes(), bytes(chunk)]


def _request(ctx: zmq.Context, endpoint: str, curve: Curve | None, req: wire.ModelRequest,
             timeout_s: float, tries: int) -> tuple[wire.ModelReply, bytes]:
    last = "no reply"
    for _ in range(tries):
        # A REQ socket that timed out is stuck mid-exchange: each try uses a fresh one.
        sock = configure(ctx.socket(zmq.REQ), curve, server=False, max_frame=MAX_REPLY_FRAME)
        try:
            sock.connect(endpoint)
            sock.send(req.to_bytes())
            if sock.poll(int(timeout_s * 1000)):
                frames = sock.recv_multipart()
                if len(frames) != 2:
                    raise ModelFetchError(f"{endpoint}: model reply of {len(frames)} frames, expected 2")
                try:
                    reply = wire.ModelReply.from_bytes(frames[0])
                except wire.WireError as exc:
                    raise ModelFetchError(f"{endpoint}: {exc}") from None
                return reply, frames[1]
            last = f"no reply within {timeout_s:g} s"
        finally:
            sock.close(0)
    raise ModelFetchError(f"{endpoint}: model service: {last} after {tries} tries")


def fetch_model(ctx: zmq.Context, endpoint: str, model_id: str, cache: ModelCache,
                curve: Curve | None = None, timeout_s: float = 3.0, tries: int = 3,
                progress=None) -> Path:
    """Fetch model ``model_id`` from the model service at ``endpoint`` into ``cache``; its path.

    A model the cache remembers as refused is not asked for; a model whose first reply
    gives a size beyond ``MAX_MODEL_BYTES`` is refused before its second chunk."""
    why = cache.bad(model_id)
    if why is not None:
        raise ModelFetchError(f"{endpoint}: model {model_id} was refused, not fetching it again: {why}")
    parts, offset, total = [], 0, None
    while total is None or offset < total:
        reply, chunk = _request(ctx, endpoint, curve, wire.ModelRequest(model_id, offset, CHUNK_BYTES),
                                timeout_s, tries)
        if reply.status == wire.UNKNOWN_MODEL:
            raise ModelFetchError(f"{endpoint}: the model service does not hold model {model_id}")
        if reply.status != wire.OK:
            raise ModelFetchError(f"{endpoint}: the model service refused the request for {model_id}")
        if total is None:
            total = reply.total
            if total > MAX_MODEL_BYTES:
                why = (f"{endpoint}: model {model_id} is {total:,} bytes, which exceeds this "
                       f"receiver's limit (MAX_MODEL_BYTES = {MAX_MODEL_BYTES:,})")
                if not cache.has(model_id):
                    cache.mark_bad(model_id, why, for_good=False)
                raise ModelFetchError(why)
        if reply.total != total or reply.offset != offset or not chunk and offset < total \
                or offset + len(chunk) > total:
            raise ModelFetchError(f"{endpoint}: model reply out of step (offset {reply.offset}, "
                                  f"{len(chunk)} bytes, total {reply.total}; expected offset {offset})")
        parts.append(chunk)
        offset += len(chunk)
        if progress:
            progress(offset, total)
    return cache.store(model_id, b"".join(parts))


# ---------------------------------------------------------------- what a publisher serves


@dataclass(frozen=True)
class ServedModel:
    """A model file a publisher serves: its bytes and id, and ``stands_for``, the id of the
    model the streams are made with when this one decodes them in its place (a codec model
    for its full model; None: it is that model); ``how`` says which it is, in words."""

    data: bytes
    model_id: str
    stands_for: str | None = None
    path: Path | None = None
    how: str = ""
    has_plate: bool = False       # a codec model with a background plate (spec/model.md)

    @classmethod
    def of_file(cls, path, how: str = "the model file") -> ServedModel:
        """A model file served as it is (its id is its trailer's first 16 bytes)."""
        data = Path(path).read_bytes()
        return cls(data, data[-32:-16].hex(), None, Path(path), how)

    def load(self):
        """The served file as a Model (every check of load_model), from its bytes here."""
        import tempfile

        from facecast.model.modelio import load_model

        with tempfile.TemporaryDirectory(prefix="facecast-served-") as folder:
            copy = Path(folder) / f"{self.model_id}.fcm"
            copy.write_bytes(self.data)
            return load_model(copy)


def served_model(model, model_path, full: bool = False, plate_source=None) -> ServedModel:
    """What a publisher of streams made with ``model`` (read from ``model_path``) serves.

    Its codec model, read from beside it when that one was made from this very model, else
    made and kept there. ``model_path`` itself when ``full`` (``serve --full-model``), when it
    is a codec model already, or when its codec model cannot stand in for it (the reason
    is in ``how``). When ``plate_source`` (what serve streams) is the corpus the model was
    built from, the codec model carries a background plate (model/plate.py): one kept
    without a plate is made again with one."""
    from facecast.model.modelio import CODEC_FORMAT

    if full:
        return ServedModel.of_file(model_path, "the full model (--full-model)")
    if model.meta.get("format") == CODEC_FORMAT:
        return ServedModel.of_file(model_path, "a codec model")
    if model.segments:
        # A stream of a segment model codes the segments' weights; the codec model has none.
        return ServedModel.of_file(model_path, "the full model: its streams carry segment weights, "
                                               "which a codec model does not hold")
    cached = _cached_codec_model(codec_model_path(model_path), model)
    if cached is not None and cached.has_plate:
        return cached
    from facecast.model.compact import served_plate_corpus
    plate_corpus = served_plate_corpus(model, plate_source)
    if cached is not None and plate_corpus is None:
        return cached
    try:
        return _made_codec_model(model, codec_model_path(model_path), plate_corpus)
    except ModelError as exc:           # a model compact refuses (too many pixels, too large)
        return ServedModel.of_file(model_path, f"the full model: no codec model: {exc}")


def _cached_codec_model(path: Path, model) -> ServedModel | None:
    """The codec model kept at ``path`` if it is one, sound, and made from all of ``model``;
    else None (absent, damaged, another version, or from another model: made again)."""
    from facecast.model.modelio import CODEC_FORMAT, load_model

    try:
        data = read_regular(path, MAX_MODEL_BYTES, "MAX_MODEL_BYTES")
        kept = load_model(path)
    except (OSError, ModelFileError):
        return None
    meta = kept.meta
    if (meta.get("format") != CODEC_FORMAT or meta.get("source_model_id") != model.model_id
            or meta.get("components") != model.t_combined or data[-32:-16].hex() != kept.model_id):
        return None                     # (the last: replaced between the two reads)
    return ServedModel(data, kept.model_id, model.model_id, path, f"its codec model, read from {path}",
                       has_plate="plate" in meta)


def _made_codec_model(model, path: Path, plate_corpus=None) -> ServedModel:
    """``model``'s codec model, made now and kept at ``path`` (written atomically: a reader
    sees the old file or the new, never part of one); held in memory only if the folder
    cannot take it."""
    from facecast.model.compact import save_compact

    try:
        model_id = save_compact(model, path, plate_corpus=plate_corpus)
        data = read_regular(path, MAX_MODEL_BYTES, "MAX_MODEL_BYTES")
        how = f"its codec model, made and kept in {path}"
    except (OSError, ModelFileError) as exc:
        # A read-only folder or a full disk: serve it all the same, made again at each start.
        import tempfile
        with tempfile.TemporaryDirectory(prefix="facecast-codec-") as folder:
            model_id = save_compact(model, Path(folder) / "codec.fcm", plate_corpus=plate_corpus)
            data = (Path(folder) / "codec.fcm").read_bytes()
        why = getattr(exc, "strerror", None) or str(exc)
        how = f"its codec model, made ({path} not written: {why})"
    return ServedModel(data, model_id, model.model_id, path, how, has_plate=plate_corpus is not None)


def model_service_bind(endpoint: str) -> str | None:
    """Where a model service binds beside a broadcast bound at ``endpoint`` (the socket's
    last endpoint): the same interface, every interface for a wildcard (``tcp://*:P`` binds
    ``tcp://0.0.0.0:P``), on a free port; None for an endpoint that is not tcp://, whose
    receivers need ``--model-endpoint``."""
    from urllib.parse import urlsplit

    parts = urlsplit(endpoint)
    if parts.scheme != "tcp" or not parts.hostname:
        return None
    host = parts.hostname
    if host in ("*", "0.0.0.0", "::"):
        host = "*"
    elif ":" in host:
        host = f"[{host}]"              # an IPv6 address, bracketed again
    return f"tcp://{host}:*"
