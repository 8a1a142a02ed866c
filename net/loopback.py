"""Helpers for running a broadcast on loopback in one process: tests and benchmarks.

``moving_params`` makes a smooth, moving face from a model alone; ``encode``
turns parameters into a stream with the codec's public API (one-pass plan, as a
live encoder); ``running`` runs a Publisher or Relay in a thread for a ``with`` block.
"""

from __future__ import annotations

import contextlib
import threading
from fractions import Fraction

import numpy as np

from facecast.net.publisher import Publisher, Source

__all__ = ["moving_params", "encode", "source_of", "running", "reference_decode", "ModelService"]


def moving_params(model, n_frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(pose (n, 4), c (n, t)): every c a slow sinusoid within 1.5 SD, the pose a small sway."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 25.0
    sd = np.sqrt(np.asarray(model.combined_variances, dtype=np.float64))
    freq = rng.uniform(0.3, 1.5, size=len(sd))
    phase = rng.uniform(0, 2 * np.pi, size=len(sd))
    c = 1.5 * sd * np.sin(2 * np.pi * freq * t[:, None] + phase)
    poses = getattr(model, "training_poses", None)
    base = np.mean(poses, axis=0) if poses is not None and len(poses) else np.array([1.0, 0.0, 80.0, 64.0])
    scale = float(np.hypot(base[0], base[1]))
    pose = np.tile(base, (n_frames, 1)).astype(np.float64)
    pose[:, 2] += 0.03 * scale * np.sin(2 * np.pi * 0.4 * t)
    pose[:, 3] += 0.02 * scale * np.sin(2 * np.pi * 0.25 * t + 1.0)
    return pose, c


def encode(model, pose: np.ndarray, c: np.ndarray, kbps: float = 4.0, rate=25,
           intra_seconds: float = 0.2, frames_per_packet: int = 1):
    """(header, packets) of parameters, encoded one-pass."""
    from facecast.codec.encoder import encode_all, frames_of
    from facecast.codec.ratecontrol import plan_stream

    settings = plan_stream(model, kbps, Fraction(rate), intra_seconds=intra_seconds,
                           frames_per_packet=frames_per_packet)
    encoder, packets = encode_all(settings, frames_of(pose, c))
    return settings.header, packets


def source_of(header, packets, name: str = "loopback") -> Source:
    periods = packets[-1].pts + packets[-1].n_frames
    size = len(header.to_bytes()) + sum(len(p) for p in packets)
    return Source(header, list(packets), periods, name,
                  round(8 * size * float(header.rate) / periods / 1000, 3))


def reference_decode(header, packets, model) -> dict[int, np.ndarray]:
    """pts -> vector (pose, c) of a lossless decode: what a receiver must show."""
    from facecast.codec.bitstream import Decoder
    decoder = Decoder(header, model)
    return {f.pts: np.concatenate([f.pose, f.c]) for p in packets for f in decoder.decode(bytes(p))}


@contextlib.contextmanager
def running(target, *args, **kwargs):
    """Run ``target.run(*args, stop=event, **kwargs)`` in a thread; stop and close it on exit."""
    stop = threading.Event()
    result: dict = {}

    def work():
        try:
            result["stats"] = target.run(*args, stop=stop, **kwargs)
        except BaseException as exc:          # surfaced to the with-block's owner on exit
            result["error"] = exc

    thread = threading.Thread(target=work, daemon=True, name=f"loopback-{type(target).__name__}")
    thread.start()
    try:
        yield result
    finally:
        stop.set()
        thread.join(10)
        target.close()
    if "error" in result:
        raise result["error"]


def publisher(model_path, bind: str = "tcp://127.0.0.1:*", **kwargs) -> Publisher:
    return Publisher(model_path, bind, **kwargs)


class ModelService:
    """A model service on 127.0.0.1 for tests and benchmarks: a ROUTER answering model
    requests from a dict id -> file bytes, in a thread (or never answering: ``silent``)."""

    def __init__(self, files: dict[str, bytes], silent: bool = False):
        import zmq

        self.files, self.silent, self.requests = files, silent, 0
        self.sock = zmq.Context.instance().socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.bind("tcp://127.0.0.1:*")
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.port = int(self.endpoint.rsplit(":", 1)[1])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from facecast.net.models import answer_request

        while not self._stop.is_set():
            if not self.sock.poll(50):
                continue
            frames = self.sock.recv_multipart()
            self.requests += 1
            if not self.silent and len(frames) >= 3 and frames[1] == b"":       # REQ: id, "", body
                self.sock.send_multipart(frames[:2] + answer_request(frames[2:], self.files.get))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close(0)
