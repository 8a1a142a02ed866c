"""Face PSNR under packet loss, per coding scheme (issue 16 part 4; issue 5 point 6 before it).

For each held-out GRID clip: project it with the model (corpus landmarks), encode it at
--kbps with one frame per packet under each scheme, then drop packets between the
encoder and the decoder (the network code is not involved: this measures the bitstream,
spec/bitstream.md), decode what arrives with the reference decoder, and conceal every
frame not decoded in time with an interpolation plugin (default ``linear``), as the
player does: a frame is shown if it was decoded by its display time, ``--jitter``
frames after it was sent; otherwise it is interpolated from the frames decoded by then.
Each output frame is rendered onto the original frame and the face PSNR pooled over all
clips (as ``facecast eval codec``). The first packet of a clip is never dropped: joining
is the late-join benchmark's subject.

Schemes (a stream and how the receiver decodes it):

=====================  ==================================================================
``predictive``         version 1: an intra packet every --intra s, the rest predicted
                       from the packet before (a loss costs every frame to the next intra)
``all-intra``          every packet intra
``all-intra-2x``       every packet intra, at twice --kbps
``long-term``          version 2: the packets between intra packets predict from the last
                       intra packet; the decoder refuses those whose reference was lost
``long-term-conceal``  the same stream; the decoder conceals (Decoder(conceal=True))
``long-term-repeat``   version 2, each intra packet repeated after --repeat packets (its
                       bytes in the rate), concealing decoder
``<scheme>+fecK``      any of the above with an XOR parity message after every K packets
                       (size: the group's longest packet + 3 bytes; a group that loses one
                       message gets it back at the parity's arrival), parity in the rate
=====================  ==================================================================

Losses: independent with each probability of --losses, and bursts of each length of
--bursts at 10 % overall (a loss event starts with probability 0.1 / N and takes N
consecutive messages: net.receiver.LossModel's model), --seeds patterns each.

    python benchmarks/bench_net_loss.py [--model out/bench/build-100-mean.fcm] [--clips 12]
        [--kbps 2] [--seeds 6] [--schemes predictive all-intra long-term-conceal ...]
        [--interp linear] [--jitter 3] [--plan two-pass]

Prints one JSON object and writes out/bench/net_loss.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np
from _common import CORPUS, OUT, ROOT, need_corpus

SCHEMES = {
    "predictive": {"long_term": False},
    "all-intra": {"long_term": False, "intra_seconds": 0.04},
    "all-intra-2x": {"long_term": False, "intra_seconds": 0.04, "rate_factor": 2.0},
    "long-term": {"long_term": True},
    "long-term-conceal": {"long_term": True, "conceal": True},
    "long-term-repeat": {"long_term": True, "conceal": True, "repeat": True},
}
DEFAULT_SCHEMES = ["predictive", "all-intra", "all-intra-2x", "long-term", "long-term-conceal",
                   "long-term-repeat", "predictive+fec4", "long-term-conceal+fec4"]


def main(argv=None) -> int:
    args = _parse_args(argv)

    from facecast.corpus.reader import held_out_corpus, open_corpus
    from facecast.model.clips import clip_params
    from facecast.model.modelio import load_model
    from facecast.plugins.interpolation import interpolators

    from facecast.progress import track

    need_corpus(Path(args.corpus))
    for name in args.schemes:
        _scheme(name)                                     # unknown names fail before any work
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(args.corpus), args.clips)
    interp = interpolators.get(args.interp)
    patterns = [(p, 1) for p in args.losses] + [(0.10, b) for b in args.bursts]
    tally = {name: _Tally() for name in args.schemes}
    started = time.perf_counter()
    for item in track(list(clip_params(model, corpus)), "clips"):
        faces = _ClipFaces(model, item)
        streams = {}
        for name in args.schemes:
            base, fec = _scheme(name)
            if base not in streams:
                streams[base] = _encode(model, item.sequence, base, args)
            _measure(model, faces, streams[base], base, fec, patterns, interp, args, tally[name],
                     item.clip.name)
    result = {"model": args.model, "model_id": model.model_id, "clips": args.clips,
              "kbps_target": args.kbps, "intra_s": args.intra, "repeat_after": args.repeat,
              "plan": args.plan, "interp": args.interp, "jitter_frames": args.jitter,
              "seeds": args.seeds, "frames_per_packet": 1,
              "schemes": {name: tally[name].summary(patterns) for name in args.schemes}}
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["machine"] = "shared 2-core machine, loaded by other jobs"
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "net_loss.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


def _parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "build-100-mean.fcm"))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=12, help="held-out clips (default 12)")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--intra", type=float, default=0.5, help="seconds between intra packets")
    ap.add_argument("--repeat", type=int, default=3,
                    help="long-term-repeat: repeat each intra packet after this many packets")
    ap.add_argument("--schemes", nargs="+", default=DEFAULT_SCHEMES)
    ap.add_argument("--losses", nargs="+", type=float, default=[0.01, 0.05, 0.10, 0.20])
    ap.add_argument("--bursts", nargs="+", type=int, default=[2, 3, 4, 5])
    ap.add_argument("--seeds", type=int, default=6, help="loss patterns per clip and loss")
    ap.add_argument("--interp", default="linear", help="interpolation plugin that conceals")
    ap.add_argument("--jitter", type=int, default=3, help="frames a frame may arrive late")
    ap.add_argument("--plan", choices=("two-pass", "one-pass"), default="two-pass",
                    help="two-pass: every second fitted; one-pass: the clip as the plan's sample")
    return ap.parse_args(argv)


def _scheme(name: str) -> tuple[str, int]:
    """(base scheme, FEC group size or 0) of a name like 'long-term+fec4'."""
    base, _, fec = name.partition("+fec")
    if base not in SCHEMES or (fec and not fec.isdigit()):
        sys.exit(f"--schemes: {name!r}; schemes are {', '.join(SCHEMES)}, each optionally +fecK")
    return base, int(fec or 0)


@dataclass
class _Stream:
    header: object
    packets: list
    size: int                     # stream-file bytes, header included
    periods: int
    exact: dict                   # pts -> (face SSE, count) of the lossless decode


def _encode(model, seq, base: str, args) -> _Stream:
    from facecast.codec.encoder import encode_all, stream_file_bytes
    from facecast.codec.ratecontrol import plan_stream, plan_two_pass

    opts = SCHEMES[base]
    kbps = args.kbps * opts.get("rate_factor", 1.0)
    plan = {"intra_seconds": opts.get("intra_seconds", args.intra), "frames_per_packet": 1,
            "long_term": opts["long_term"], "repeat_intra": args.repeat if opts.get("repeat") else 0}
    if args.plan == "two-pass":
        settings, schedule = plan_two_pass(model, kbps, seq, 25, **plan)
    else:
        settings, schedule = plan_stream(model, kbps, 25, sample=[seq], **plan), {}
    encoder, packets = encode_all(settings, seq.frames(), schedule)
    size = encoder.header_bytes + sum(stream_file_bytes(len(p.data)) for p in packets)
    return _Stream(settings.header, packets, size, seq.n_periods, {})


class _ClipFaces:
    """One clip's frames by pts, and the face error of a parameter vector drawn onto one."""

    def __init__(self, model, item):
        from facecast.model.regions import region_masks

        seq = item.sequence
        self.model = model
        self.pts = [int(p) for p in seq.pts]
        self.images = {int(p): img for p, img in zip(seq.pts, item.images)}
        self.masks = {int(p): region_masks(lm, img.shape[:2])["face"]
                      for p, img, lm in zip(seq.pts, item.images, item.landmarks)}

    def error(self, pts: int, v: np.ndarray) -> tuple[float, int]:
        """Face SSE and value count of vector v rendered onto frame pts (as ErrorPool)."""
        model = self.model
        c = np.zeros(model.t_combined)
        c[:len(v) - 4] = v[4:]
        out = model.renderer.render(v[:4], c, self.images[pts])
        diff = self.images[pts].astype(np.float32) - out.astype(np.float32)
        sq = (diff * diff).sum(axis=2)
        return float(sq[self.masks[pts]].sum()), int(self.masks[pts].sum()) * 3


@dataclass
class _Tally:
    """Sums over clips for one scheme: bytes and periods; per loss pattern the face SSE."""

    bytes: int = 0
    periods: int = 0
    pools: dict = field(default_factory=dict)     # pattern -> [sse, count, lost, sent, shown late]

    def pool(self, key) -> list:
        return self.pools.setdefault(key, [0.0, 0, 0, 0, 0])

    def summary(self, patterns) -> dict:
        from facecast.model.regions import psnr_from_mse

        base = psnr_from_mse(self.pools["none"][0] / self.pools["none"][1])
        out = {"kbps": round(8 * self.bytes * 25 / self.periods / 1000, 3),
               "psnr_lossless_db": round(base, 3), "losses": {}}
        for rate, burst in patterns:
            sse, n, lost, sent, concealed = self.pools[_key(rate, burst)]
            psnr = psnr_from_mse(sse / n)
            out["losses"][_key(rate, burst)] = {
                "psnr_db": round(psnr, 3), "drop_db": round(base - psnr, 3),
                "message_loss": round(lost / sent, 4), "concealed_share": round(concealed / n, 4)}
        return out


def _key(rate: float, burst: int) -> str:
    return f"{rate:g}" if burst == 1 else f"{rate:g}-burst{burst}"


def _drops(n: int, rate: float, burst: int, seed: int) -> list[bool]:
    """Which of n messages are lost: loss events start with probability rate / burst and
    take burst consecutive messages (never the first message)."""
    rng = np.random.default_rng(seed)
    out, left = [], 0
    for k in range(n):
        if left == 0 and rate > 0 and rng.random() < rate / burst:
            left = burst
        out.append(left > 0 and k > 0)
        left = max(0, left - 1)
    return out


def _messages(stream: _Stream, fec: int) -> list[tuple[str, object, int]]:
    """(kind, packet index or group, send time in pts) in send order, with parity messages."""
    out = []
    for i, p in enumerate(stream.packets):
        out.append(("packet", i, p.send_time))
        if fec and (i % fec == fec - 1 or i == len(stream.packets) - 1):
            out.append(("parity", tuple(range(i - i % fec, i + 1)), p.send_time))
    return out


def _parity_bytes(stream: _Stream, fec: int) -> int:
    from facecast.codec.encoder import stream_file_bytes

    if not fec:
        return 0
    return sum(stream_file_bytes(3 + max(len(stream.packets[j].data) for j in group))
               for kind, group, _ in _messages(stream, fec) if kind == "parity")


def _arrivals(stream: _Stream, base: str, messages, lost, model) -> dict:
    """pts -> (arrival time, vector, exact) of the first usable decode of each frame."""
    from facecast.codec.bitstream import Decoder

    from facecast.errors import BitstreamError

    decoder = Decoder(stream.header, model, conceal=SCHEMES[base].get("conceal", False))
    arrived, out = set(), {}

    def feed(i: int, when: int) -> None:
        try:
            frames = decoder.decode(stream.packets[i].data)
        except BitstreamError:
            return
        for f in frames:
            old = out.get(f.pts)
            if old is None or (not old[2] and not decoder.last_concealed):
                out[f.pts] = (when, np.concatenate([f.pose, f.c]), not decoder.last_concealed)

    for (kind, ref, when), gone in zip(messages, lost):
        if gone:
            continue
        if kind == "packet":
            arrived.add(ref)
            feed(ref, when)
        else:
            missing = [i for i in ref if i not in arrived]
            if len(missing) == 1:                   # XOR parity rebuilds one lost packet
                arrived.add(missing[0])
                feed(missing[0], when)
    return out


def _measure(model, faces: _ClipFaces, stream: _Stream, base: str, fec: int, patterns, interp,
             args, tally: _Tally, clip_name: str) -> None:
    """Pool the face error of one scheme's stream of one clip, lossless and under each loss."""
    messages = _messages(stream, fec)
    if not stream.exact:
        decoded = _arrivals(stream, base, messages, [False] * len(messages), model)
        stream.exact = {p: faces.error(p, v) for p, (_, v, _) in decoded.items() if p in faces.images}
    tally.bytes += stream.size + _parity_bytes(stream, fec)
    tally.periods += stream.periods
    none = tally.pool("none")
    for p in faces.pts:
        none[0] += stream.exact[p][0]
        none[1] += stream.exact[p][1]
    for rate, burst in patterns:
        pool = tally.pool(_key(rate, burst))
        for seed in range(args.seeds):
            lost = _drops(len(messages), rate, burst,
                          zlib.crc32(f"{clip_name}:{rate}:{burst}:{seed}".encode()))
            decoded = _arrivals(stream, base, messages, lost, model)
            shown = _shown(faces.pts, decoded, interp, args.jitter)
            for p, (v, exact) in shown.items():
                sse, n = stream.exact[p] if exact else faces.error(p, v)
                pool[0] += sse
                pool[1] += n
                pool[4] += 0 if exact else n
            pool[2] += sum(lost)
            pool[3] += len(lost)


# As player/timeline.py: extrapolate at most this many frames past the newest frame, then hold.
MAX_EXTRAPOLATE = 2.0


def _shown(all_pts: list[int], decoded: dict, interp, jitter: int) -> dict:
    """pts -> (vector shown, exact?): the decoded frame if it arrived by its display time
    (``jitter`` frames after its send time), else what the player's timeline shows: the
    plugin's value from the frames decoded by then (up to ``support + 1`` on each side),
    extrapolating at most MAX_EXTRAPOLATE frames."""
    out = {}
    support = max(1, int(getattr(interp, "support", 2)))
    for p in all_pts:
        got = decoded.get(p)
        if got is not None and got[0] <= p + jitter:
            out[p] = (got[1], got[2])
            continue
        known = sorted((q, v) for q, (when, v, _) in decoded.items() if when <= p + jitter)
        before = [(q, v) for q, v in known if q < p][-(support + 1):]
        after = [(q, v) for q, v in known if q > p][:support + 1]
        if not before and not after:
            continue                               # nothing yet to show: not counted
        query = float(p)
        if not after:
            query = min(query, before[-1][0] + MAX_EXTRAPOLATE)
        elif not before:
            query = max(query, after[0][0] - MAX_EXTRAPOLATE)
        times = np.array([q for q, _ in before + after], dtype=np.float64)
        values = np.array([v for _, v in before + after])
        out[p] = (interp.interpolate(times, values, np.array([query]))[0], False)
    return out


if __name__ == "__main__":
    sys.exit(main())
