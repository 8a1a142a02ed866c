"""Model delivery: a publisher or relay serves model files; a receiver fetches, checks and caches.

A receiver that lacks the model a stream names asks the model service (a
ROUTER socket; the HEADER's info map gives its port, on the host of the
broadcast endpoint) for the model file chunk by chunk, checks the file's
SHA-256 trailer and that its first 16 bytes are the id the stream names, and
only then moves it into its cache folder as ``<model_id>.fcm``. A file that
fails the check is never written under that name.
"""

from __future__ import annotations

import hashlib
import os
import secrets
from pathlib import Path

import zmq

from facecast.net import wire
from facecast.net.sockets import MAX_REPLY_FRAME, Curve, NetError, configure

__all__ = ["ModelCache", "ModelFetchError", "default_cache_dir", "verify_model_bytes",
           "answer_request", "fetch_model", "CHUNK_BYTES"]

CHUNK_BYTES = 256 * 1024


class ModelFetchError(NetError):
    """A model could not be fetched, or what arrived is not the model asked for."""


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "facecast" / "models"


def verify_model_bytes(data: bytes, model_id: str, where: str) -> None:
    """A model file's bytes must end in their own SHA-256, whose first 16 bytes are ``model_id``."""
    if len(data) < 64:
        raise ModelFetchError(f"{where}: {len(data)} bytes is no model file")
    digest = hashlib.sha256(memoryview(data)[:-32]).digest()
    if digest != bytes(data[-32:]):
        raise ModelFetchError(f"{where}: content hash mismatch: the model arrived corrupt")
    if digest[:16].hex() != model_id:
        raise ModelFetchError(f"{where}: the file is model {digest[:16].hex()}, not {model_id} "
                              "as the stream names")


class ModelCache:
    """A folder of model files named by id; every file entering it has been hash-checked."""

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = Path(folder) if folder is not None else default_cache_dir()

    def path(self, model_id: str) -> Path:
        return self.folder / f"{model_id}.fcm"

    def has(self, model_id: str) -> bool:
        return self.path(model_id).is_file()

    def store(self, model_id: str, data: bytes) -> Path:
        verify_model_bytes(data, model_id, f"model {model_id}")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp = self.folder / f".{model_id}.{secrets.token_hex(4)}.part"
            tmp.write_bytes(data)
            os.replace(tmp, self.path(model_id))
        except OSError as exc:
            raise ModelFetchError(f"{self.folder}: cannot write the model cache: {exc}") from None
        return self.path(model_id)

    def read(self, model_id: str) -> bytes | None:
        try:
            return self.path(model_id).read_bytes()
        except OSError:
            return None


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
    """Fetch model ``model_id`` from the model service at ``endpoint`` into ``cache``; its path."""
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
        if reply.total != total or reply.offset != offset or not chunk and offset < total \
                or offset + len(chunk) > total:
            raise ModelFetchError(f"{endpoint}: model reply out of step (offset {reply.offset}, "
                                  f"{len(chunk)} bytes, total {reply.total}; expected offset {offset})")
        parts.append(chunk)
        offset += len(chunk)
        if progress:
            progress(offset, total)
    return cache.store(model_id, b"".join(parts))
