"""``facecast batch encode``: every clip of a corpus to its own stream file, resumably.

Each clip is one job: its parameters by projection with the corpus landmarks, the
two-pass plan and the encoder exactly as ``facecast encode MODEL CORPUS --clip CLIP``
runs them (so ``DIR/<clip>.fcs`` holds the same bytes), the file written atomically,
then the stream decoded again and rendered over the clip's frames for its face PSNR.
The jobs run in this process one after another, or as Dask tasks on a cluster
(model/engine.py), where a job whose worker dies is run again by Dask.

``DIR/manifest.json`` records the settings and, per clip, its status ("done" or
"failed"), frames, bytes, rate, PSNR and the stream's SHA-256, rewritten (atomically)
as each clip finishes, so a batch that is stopped loses nothing already written and a
second run skips every clip whose stream is there with the recorded hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from facecast.errors import FacecastError
from facecast.files import write_bytes, write_text
from facecast.progress import Progress

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "facecast-batch-manifest"
MANIFEST_VERSION = 1
# A manifest is ours to read back: it is refused above this size rather than parsed.
MAX_MANIFEST_BYTES = 64 << 20


class BatchError(FacecastError, ValueError):
    """A batch cannot run (its folder holds another batch), or some of its clips failed."""


@dataclass(frozen=True)
class EncodeJob:
    """One clip to encode: where the model and corpus are, how, and where the stream goes."""

    model: str
    corpus: str
    clip: str
    kbps: float
    intra: float
    frames_per_packet: int | None
    output: str


# One model per worker process, loaded by the first job that needs it: a batch's jobs all
# use the same file, and a model is ~50 MB to read and check.
_LOADED: dict[tuple, object] = {}


def _model(path: str):
    from facecast.model.modelio import load_model

    st = os.stat(path)
    key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    if key not in _LOADED:
        _LOADED.clear()
        _LOADED[key] = load_model(path)
    return _LOADED[key]


def encode_clip_stream(model, corpus: str, clip: str, kbps: float, intra: float,
                       frames_per_packet: int | None):
    """(stream bytes, the sequence coded, settings) of one corpus clip: ``facecast encode``'s
    steps for a corpus clip (cli/codec.py ``cmd_encode``) in the same order with the same
    defaults, so the bytes are the same."""
    from facecast.codec.bitstream import stream_bytes
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.model.clips import input_params

    seq, _name, item = input_params(model, Path(corpus), clip)
    rate = seq.rate
    with_segments = bool(getattr(model, "segments", ()))
    if with_segments:
        from facecast.model.segments import sequence_with_segments
        seq = sequence_with_segments(model, seq, item.images, item.landmarks)
    settings, schedule = plan_two_pass(model, kbps, seq, rate, intra_seconds=intra,
                                       frames_per_packet=frames_per_packet)
    encoder, packets = encode_all(settings, seq.frames(), schedule)
    if with_segments:
        decoded = {p: (r[:4], r[4:4 + settings.header.n_c]) for p, r in encoder.reconstructions.items()}
        seq = sequence_with_segments(model, seq, item.images, item.landmarks, decoded)
        encoder, packets = encode_all(settings, seq.frames(), schedule)
    return stream_bytes(settings.header, packets), seq, settings


def stream_psnr(model, corpus: str, clip: str, data: bytes) -> dict:
    """Face, mouth and eyes PSNR of a stream's decoded frames over the clip's own frames
    (streamed again from the video, so a long clip is never held), as ``eval codec`` pools
    them: a frame the stream dropped shows the last one decoded."""
    from facecast.codec.bitstream import Decoder, split_stream
    from facecast.corpus.reader import Corpus, iter_labelled_frames, open_corpus
    from facecast.model.regions import ErrorPool
    from facecast.model.segments import render_with_segments

    header, packets = split_stream(data, where=clip)
    decoder = Decoder(header, model)
    decoded = {f.pts: f for p in packets for f in decoder.decode(p)}
    pool, last = ErrorPool(), None
    one = Corpus(Path(corpus), (open_corpus(corpus).clip(clip),))
    for _name, index, image, landmarks in iter_labelled_frames(one, progress=False):
        f = decoded.get(index, last)
        last = f
        if f is None:
            continue
        segs = list(f.segments or ()) + [None] * (len(model.segments) - len(f.segments or ()))
        pool.add(image, render_with_segments(model, f.pose, f.c, segs, image), landmarks)
    return {k: round(pool.psnr(k), 3) for k in ("face", "mouth", "eyes")}


def run_encode_job(job: EncodeJob) -> dict:
    """One clip: encode, write ``job.output`` atomically, measure; the manifest entry."""
    start = time.perf_counter()
    model = _model(job.model)
    data, seq, settings = encode_clip_stream(model, job.corpus, job.clip, job.kbps, job.intra,
                                            job.frames_per_packet)
    write_bytes(job.output, data)
    psnr = stream_psnr(model, job.corpus, job.clip, data)
    seconds = seq.n_periods / float(seq.rate)
    return {"status": "done", "stream": Path(job.output).name, "frames": len(seq.pose),
            "bytes": len(data), "kbps": round(8 * len(data) / seconds / 1000, 4),
            "psnr_db": psnr["face"], "mouth_psnr_db": psnr["mouth"], "eyes_psnr_db": psnr["eyes"],
            "n_c": int(settings.header.n_c),
            "sha256": hashlib.sha256(data).hexdigest(),
            "seconds": round(time.perf_counter() - start, 3)}


# --------------------------------------------------------------------------- the manifest


def _settings(model_id: str, kbps: float, intra: float, frames_per_packet: int | None) -> dict:
    return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "model_id": model_id,
            "kbps": kbps, "intra": intra, "frames_per_packet": frames_per_packet}


def read_manifest(folder: Path, settings: dict) -> dict:
    """The clips already recorded in ``folder``'s manifest; {} if there is none. A manifest
    of another model or other settings is an error: a folder holds one batch."""
    path = folder / MANIFEST
    if not path.exists():
        return {}
    from facecast.files import read_regular

    try:
        found = json.loads(read_regular(path, MAX_MANIFEST_BYTES, "MAX_MANIFEST_BYTES"))
    except (OSError, ValueError) as exc:
        raise BatchError(f"{path}: cannot read the manifest ({exc}); move it away to start "
                         "the batch again") from None
    if not isinstance(found, dict) or not isinstance(found.get("clips"), dict):
        raise BatchError(f"{path}: not a batch manifest")
    theirs = {k: found.get(k) for k in settings}
    if theirs != settings:
        diff = ", ".join(f"{k} {theirs[k]!r} (asked {settings[k]!r})" for k in settings
                         if theirs[k] != settings[k])
        raise BatchError(f"{path}: this folder holds a batch with other settings: {diff}; "
                         "use another folder")
    return found["clips"]


def _write_manifest(folder: Path, settings: dict, clips: dict, summary: dict | None = None) -> None:
    body = dict(settings, clips=clips)
    if summary is not None:
        body["summary"] = summary
    write_text(folder / MANIFEST, json.dumps(body, indent=1, sort_keys=True) + "\n")


def already_done(folder: Path, entry: dict | None) -> bool:
    """True if ``entry`` says done and its stream is there with the hash recorded."""
    if not entry or entry.get("status") != "done" or not entry.get("stream"):
        return False
    path = folder / entry["stream"]
    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest() == entry.get("sha256")
    except OSError:
        return False


# --------------------------------------------------------------------------- the batch


def batch_encode(model_path, corpus_root, folder, kbps: float, intra: float = 0.5,
                 frames_per_packet: int | None = None, client=None, clips: int | None = None,
                 retries: int = 3, progress: bool = True) -> dict:
    """Encode every clip (the first ``clips``) of ``corpus_root`` into ``folder``; the manifest.

    With ``client`` (a ``distributed.Client``) the clips are Dask tasks, retried ``retries``
    times; without, they run here one by one. A failed clip is recorded with its error and
    the batch goes on; the caller sees ``summary["failed"]``."""
    from facecast.corpus.reader import open_corpus
    from facecast.model.modelio import load_model

    folder = Path(folder)
    model_id = load_model(model_path).model_id
    corpus = open_corpus(corpus_root, clips=clips)
    folder.mkdir(parents=True, exist_ok=True)
    settings = _settings(model_id, kbps, intra, frames_per_packet)
    recorded = read_manifest(folder, settings)
    names = [c.name for c in corpus.clips]
    entries = {n: recorded[n] for n in names if already_done(folder, recorded.get(n))}
    skipped = len(entries)
    jobs = [EncodeJob(str(Path(model_path).resolve()), str(Path(corpus_root).resolve()), n, kbps,
                      intra, frames_per_packet, str((folder / f"{n}.fcs").resolve()))
            for n in names if n not in entries]
    start = time.perf_counter()
    with Progress("batch encode", total=len(jobs), enabled=progress) as bar:
        for name, entry in _run(jobs, client, retries):
            entries[name] = entry
            _write_manifest(folder, settings, _ordered(entries, names))
            bar.update()
    done = sum(1 for e in entries.values() if e.get("status") == "done")
    summary = {"clips": len(names), "done": done, "failed": len(names) - done,
               "skipped": skipped, "encoded": len(jobs) - (len(names) - done),
               "seconds": round(time.perf_counter() - start, 2),
               "workers": 1 if client is None else len(client.scheduler_info().get("workers", {}))}
    _write_manifest(folder, settings, _ordered(entries, names), summary)
    return dict(settings, clips=_ordered(entries, names), summary=summary)


def _ordered(entries: dict, names: list[str]) -> dict:
    return {n: entries[n] for n in names if n in entries}


def _failure(exc: BaseException) -> dict:
    text = str(exc).strip().splitlines()
    return {"status": "failed", "error": f"{type(exc).__name__}: {text[0] if text else ''}"[:500]}


def _run(jobs: list[EncodeJob], client, retries: int):
    """Yield (clip, manifest entry) as each job ends, here or on the cluster."""
    if client is None:
        for job in jobs:
            try:
                yield job.clip, run_encode_job(job)
            except (FacecastError, OSError, ValueError) as exc:
                yield job.clip, _failure(exc)
        return
    from distributed import as_completed

    futures = client.map(run_encode_job, jobs, key=[f"encode-{j.clip}-{j.kbps}" for j in jobs],
                         retries=retries, pure=False)
    clip_of = {f.key: j.clip for f, j in zip(futures, jobs)}
    for future in as_completed(futures):
        name = clip_of[future.key]
        if future.status == "error":
            yield name, _failure(future.exception())
        else:
            yield name, future.result()
        future.release()
