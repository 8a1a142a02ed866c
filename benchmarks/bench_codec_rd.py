"""Rate-distortion: the facecast codec against libx264, libx265 and libsvtav1 on the same faces.

On held-out GRID clips (not in the model's training list): for each clip a fixed
128x160 crop (w x h) centred on the clip's mean landmark position. The facecast
codec encodes the clip's parameters (landmarks -> ``project``) two-pass at each
target rate, and its decoded faces are rendered onto the original frames; the
conventional codecs (PyAV) encode the cropped frames, yuv420p, at a sweep of
CRF values (x264 veryslow, x265 slow, SVT-AV1 preset 4; their own default GOP, so
one key frame per clip: generous to them, as facecast sends an intra frame
every 0.5 s). Every PSNR is over the same pixels: the face region of each frame
(facecast.model.regions: the landmarks' hull shrunk by 3 px) inside the crop, pooled
over frames. Rates are the bytes written (stream-file bytes with headers for
facecast, all packets for the others) over the clips' duration.

For each facecast point it reports the bitrate each other codec needs for the
same PSNR (log-rate interpolation along its curve) and the ratio, where the
curves overlap. Writes a JSON table and a PNG plot (matplotlib, Agg).

    python benchmarks/bench_codec_rd.py [--model out/bench/build-100-mean.fcm [MODEL ...]] \\
        [--clips 10] [--kbps 0.5 1 2 4 8] [-o out/bench/codec_rd]

With several models (say the 95 % model and a 99 % one, whose ceiling is higher), each
gets its own curve and ratios, and the envelope (at each PSNR, the least rate any of
them needs) is what a broadcaster choosing the model for its rate would get.
"""

from __future__ import annotations

import os

os.environ.setdefault("SVT_LOG", "1")            # SVT-AV1: warnings and errors only

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from fractions import Fraction  # noqa: E402
from pathlib import Path  # noqa: E402

import av  # noqa: E402
import numpy as np  # noqa: E402

from _common import CORPUS, ROOT, need_corpus  # noqa: E402
from facecast.codec.bitstream import Decoder, split_stream, stream_bytes  # noqa: E402
from facecast.codec.encoder import encode_all  # noqa: E402
from facecast.model.combined import render  # noqa: E402
from facecast.model.modelio import load_model  # noqa: E402
from facecast.codec.ratecontrol import plan_two_pass  # noqa: E402
from facecast.evaluation.codec import clip_params, held_out_corpus  # noqa: E402
from facecast.corpus.reader import Corpus, iter_video, open_corpus  # noqa: E402
from facecast.model.regions import psnr_from_mse, region_masks  # noqa: E402

CROP_W, CROP_H = 128, 160
FPS = 25
CODECS = {
    "libx264": ({"preset": "veryslow"}, "h264", "crf", [51, 45, 40, 36, 33, 30, 27, 24, 21, 18, 15, 12]),
    "libx265": ({"preset": "slow", "x265-params": "log-level=error"}, "hevc", "crf",
                [51, 45, 40, 36, 33, 30, 27, 24, 21, 18, 15, 12]),
    "libsvtav1": ({"preset": "4"}, "libdav1d", "crf", [63, 58, 53, 48, 43, 38, 33, 28, 23, 18, 13]),
}


class Pool:
    """Face-region squared error and count, and bytes, pooled over clips."""

    def __init__(self):
        self.sse, self.count, self.bytes = 0.0, 0, 0

    def add(self, original_crop, decoded_crop, mask):
        d = original_crop.astype(np.float64) - decoded_crop.astype(np.float64)
        self.sse += float((d * d).sum(axis=2)[mask].sum())
        self.count += int(mask.sum()) * 3

    def psnr(self):
        return psnr_from_mse(self.sse / max(self.count, 1))


def crop_origin(landmarks: list[np.ndarray], size: tuple[int, int]) -> tuple[int, int]:
    h, w = size
    centre = np.mean([lm.mean(axis=0) for lm in landmarks], axis=0)
    x0 = int(np.clip(round(centre[0] - CROP_W / 2), 0, w - CROP_W))
    y0 = int(np.clip(round(centre[1] - CROP_H / 2), 0, h - CROP_H))
    return x0, y0


def conventional(name: str, crops: list[np.ndarray], value: int) -> tuple[int, list[np.ndarray]]:
    """(bytes, decoded RGB crops) of one clip through one codec at one CRF."""
    options, decoder_name, key, _ = CODECS[name]
    enc = av.CodecContext.create(name, "w")
    enc.width, enc.height, enc.pix_fmt = CROP_W, CROP_H, "yuv420p"
    enc.time_base, enc.framerate = Fraction(1, FPS), Fraction(FPS)
    enc.options = {**options, key: str(value)}
    packets = []
    for i, rgb in enumerate(crops):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame = frame.reformat(format="yuv420p")
        frame.pts = i
        packets += enc.encode(frame)
    packets += enc.encode(None)
    size = sum(p.size for p in packets) + len(enc.extradata or b"")
    dec = av.CodecContext.create(decoder_name, "r")
    if enc.extradata:
        dec.extradata = enc.extradata
    out = []
    for p in packets:
        out += [f.to_ndarray(format="rgb24") for f in dec.decode(p)]
    out += [f.to_ndarray(format="rgb24") for f in dec.decode(None)]
    if len(out) != len(crops):
        raise RuntimeError(f"{name}: decoded {len(out)} of {len(crops)} frames")
    return size, out


def interpolate_rate(curve: list[tuple[float, float]], psnr: float) -> float | None:
    """The rate at which a (kbps, psnr) curve reaches ``psnr``, log-rate linear; None outside it."""
    pts = sorted(curve)
    for (r0, p0), (r1, p1) in zip(pts, pts[1:]):
        if min(p0, p1) <= psnr <= max(p0, p1) and p0 != p1:
            t = (psnr - p0) / (p1 - p0)
            return math.exp(math.log(r0) + t * (math.log(r1) - math.log(r0)))
    return None


def ratio_rows(table: dict, codecs: list[str], points: list[dict]) -> list[dict]:
    """For each facecast point, the rate each conventional codec needs for its PSNR, and the ratio."""
    rows = []
    for point in points:
        row = {"facecast_kbps": point["kbps"], "psnr_db": point["psnr_db"]}
        if "model" in point:
            row["model"] = point["model"]
        for name in codecs:
            rate = interpolate_rate([(q["kbps"], q["psnr_db"]) for q in table[name]], point["psnr_db"])
            row[f"{name}_kbps"] = None if rate is None else round(rate, 3)
            row[f"{name}_ratio"] = None if rate is None else round(rate / point["kbps"], 1)
        rows.append(row)
    return rows


def envelope_rows(table: dict, codecs: list[str]) -> list[dict]:
    """Ratio rows of the envelope of the facecast curves: the points of each model that no
    other model's curve reaches (log-rate interpolated) at a lower rate. That is what a
    broadcaster who picks the model for the rate gets."""
    curves = table.get("facecast_models") or {"facecast": table["facecast"]}
    keep = []
    for label, curve in curves.items():
        for p in curve:
            cheaper = False
            for other, oc in curves.items():
                if other == label:
                    continue
                rate = interpolate_rate([(q["kbps"], q["psnr_db"]) for q in oc], p["psnr_db"])
                dominated = any(q["kbps"] <= p["kbps"] and q["psnr_db"] >= p["psnr_db"] for q in oc)
                if dominated or (rate is not None and rate < p["kbps"]):
                    cheaper = True
            if not cheaper:
                keep.append(dict(p, model=label))
    return ratio_rows(table, codecs, sorted(keep, key=lambda p: p["kbps"]))


def main() -> int:
    args = _parse_args()
    if args.replot:
        result = json.loads(Path(args.output + ".json").read_text())
        result["envelope"] = envelope_rows(result["table"], [n for n in CODECS if n in result["table"]])
        Path(args.output + ".json").write_text(json.dumps(result, indent=1) + "\n")
        plot(result, args.output + ".png")
        print(json.dumps(result))
        return 0
    models = [load_model(m) for m in args.model]
    labels = _model_labels(models, args.model)
    corpus = open_corpus(need_corpus(Path(args.corpus)))
    for m in models:                              # clips held out of every model
        corpus = held_out_corpus(m, corpus)
    corpus = Corpus(corpus.root, corpus.clips[:args.clips])
    ours = {(label, k): Pool() for label in labels for k in args.kbps}
    unquantised = {label: Pool() for label in labels}
    theirs = {(name, v): Pool() for name in args.codecs for v in CODECS[name][3]}
    seconds = 0.0
    started = time.perf_counter()
    for clip in corpus.clips:
        items = [next(iter(clip_params(m, Corpus(corpus.root, (clip,))))) for m in models]
        video = list(iter_video(clip))                     # every frame, for the video codecs
        crop = _crop_of(items[0], video)
        seconds += len(video) / FPS
        for model, label, it in zip(models, labels, items):
            _facecast_points(model, it.sequence, video, crop, args.kbps,
                             {k: ours[(label, k)] for k in args.kbps}, unquantised[label],
                             {"frames_per_packet": args.frames_per_packet,
                              "long_term": not args.no_long_term})
        for name in args.codecs:
            _conventional_points(name, crop, {v: theirs[(name, v)] for v in CODECS[name][3]})
        print(f"{clip.name}: done ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    curves, table = _rd_table(args, labels, ours, unquantised, theirs, seconds)
    codecs = [n for n in CODECS if n in table]
    out = {"benchmark": "codec_rd", "clips": len(corpus.clips), "seconds_of_video": round(seconds, 2),
           "frames_per_packet": args.frames_per_packet, "long_term": not args.no_long_term,
           "crop": [CROP_W, CROP_H], "model_id": models[0].model_id, "t_combined": models[0].t_combined,
           "models": [{"label": la, "file": f, "model_id": m.model_id, "t_combined": m.t_combined}
                      for la, f, m in zip(labels, args.model, models)],
           "table": table, "equal_psnr": ratio_rows(table, codecs, curves[labels[0]]),
           "equal_psnr_by_model": {la: ratio_rows(table, codecs, curves[la]) for la in labels},
           "envelope": envelope_rows(table, codecs),
           "elapsed_s": round(time.perf_counter() - started, 1)}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output + ".json").write_text(json.dumps(out, indent=1) + "\n")
    plot(out, args.output + ".png")
    print(json.dumps(out))
    return 0


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", nargs="+", default=[str(ROOT / "out" / "bench" / "build-100-mean.fcm")],
                    help="one or more model files (each its own curve)")
    ap.add_argument("--clips", type=int, default=10, help="held-out clips (default 10)")
    ap.add_argument("--kbps", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0, 8.0])
    ap.add_argument("--codecs", nargs="+", default=list(CODECS))
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench" / "codec_rd"),
                    help="writes OUTPUT.json and OUTPUT.png")
    ap.add_argument("--replot", action="store_true", help="only redraw OUTPUT.png from OUTPUT.json")
    ap.add_argument("--frames-per-packet", type=int, default=None,
                    help="facecast's packets (default: the plan's, one packet an intra period)")
    ap.add_argument("--no-long-term", action="store_true",
                    help="version 1 even with packets shorter than the intra period (the cost of "
                         "long-term prediction, spec/bitstream.md version 2)")
    return ap.parse_args()


def _model_labels(models: list, files: list[str]) -> list[str]:
    """Each model's curve label: its t and explained variance (and its file, if those repeat)."""
    labels = [f"t={m.t_combined} ({100 * m.meta.get('combined_explained', m.meta.get('variance', 0)):.0f}%)"
              for m in models]
    if len(set(labels)) < len(labels):            # the same model size twice: name the files too
        labels = [f"{Path(f).stem} {la}" for f, la in zip(files, labels)]
    return labels


@dataclass(frozen=True)
class _Crop:
    """A clip's fixed face crop: the cropped frames, and per frame with landmarks its
    parameter row and face mask (in crop coordinates)."""

    x0: int
    y0: int
    crops: list[np.ndarray]      # every video frame, cropped
    index: dict[int, int]        # video frame -> parameter row
    masks: dict[int, np.ndarray]

    def cut(self, image: np.ndarray) -> np.ndarray:
        return image[self.y0:self.y0 + CROP_H, self.x0:self.x0 + CROP_W]


def _crop_of(item, video: list[np.ndarray]) -> _Crop:
    """The crop centred on the clip's mean landmark position."""
    h, w = video[0].shape[:2]
    x0, y0 = crop_origin(item.landmarks, (h, w))
    crops = [np.ascontiguousarray(f[y0:y0 + CROP_H, x0:x0 + CROP_W]) for f in video]
    index = {int(p): i for i, p in enumerate(item.sequence.pts)}     # video frame -> row
    masks = {p: region_masks(item.landmarks[i] - [x0, y0], (CROP_H, CROP_W))["face"]
             for p, i in index.items()}
    return _Crop(x0, y0, crops, index, masks)


def _facecast_points(model, seq, video: list[np.ndarray], crop: _Crop, kbps_list: list[float],
                     pools: dict[float, Pool], unquantised: Pool, plan: dict) -> None:
    """Pool one clip's unquantised render and, per rate, its decoded faces (and bytes)."""
    for p, i in crop.index.items():
        plain = crop.cut(render(model, seq.pose[i], seq.c[i], video[p]))
        unquantised.add(crop.crops[p], plain, crop.masks[p])
    for kbps in kbps_list:
        settings, schedule = plan_two_pass(model, kbps, seq, **plan)
        _, packets = encode_all(settings, seq.frames(), schedule)
        data = stream_bytes(settings.header, packets)
        header, packet_bytes = split_stream(data)
        decoder = Decoder(header, model)
        decoded = {f.pts: f for pk in packet_bytes for f in decoder.decode(pk)}
        pools[kbps].bytes += len(data)
        last = None
        for p in crop.index:
            f = decoded.get(p, last)
            last = f
            face = crop.cut(render(model, f.pose, f.c, video[p]))
            pools[kbps].add(crop.crops[p], face, crop.masks[p])


def _conventional_points(name: str, crop: _Crop, pools: dict[int, Pool]) -> None:
    """Pool one clip through codec ``name`` at each of its CRF values."""
    for value in CODECS[name][3]:
        size, out = conventional(name, crop.crops, value)
        pool = pools[value]
        pool.bytes += size
        for p in crop.index:
            pool.add(crop.crops[p], out[p], crop.masks[p])


def _rd_table(args, labels: list[str], ours: dict, unquantised: dict, theirs: dict,
              seconds: float) -> tuple[dict, dict]:
    """(facecast's curve per model label, the table of every codec's (kbps, PSNR) points)."""
    def kbps_of(pool):
        return 8 * pool.bytes / seconds / 1000

    curves = {label: [{"kbps_target": k, "kbps": round(kbps_of(ours[(label, k)]), 4),
                       "psnr_db": round(ours[(label, k)].psnr(), 3)} for k in args.kbps] for label in labels}
    table = {"facecast": curves[labels[0]], "facecast_models": curves,
             "facecast_unquantised_psnr_db": round(unquantised[labels[0]].psnr(), 3),
             "facecast_unquantised_by_model": {la: round(p.psnr(), 3) for la, p in unquantised.items()}}
    for name in args.codecs:
        table[name] = [{"crf": v, "kbps": round(kbps_of(theirs[(name, v)]), 3),
                        "psnr_db": round(theirs[(name, v)].psnr(), 3)} for v in CODECS[name][3]]
    return curves, table


def plot(result: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=120)
    t = result["table"]
    styles = {"libx264": ("tab:blue", "s"), "libx265": ("tab:green", "^"), "libsvtav1": ("tab:red", "D")}
    for name, (colour, marker) in styles.items():
        if name in t:
            ax.plot([q["kbps"] for q in t[name]], [q["psnr_db"] for q in t[name]], marker=marker,
                    color=colour, label=name)
    curves = t.get("facecast_models") or {"facecast": t["facecast"]}
    unq = t.get("facecast_unquantised_by_model") or {"facecast": t["facecast_unquantised_psnr_db"]}
    greys = ["black", "dimgray", "gray"]
    for k, (label, curve) in enumerate(curves.items()):
        colour = greys[k % len(greys)]
        ax.plot([q["kbps"] for q in curve], [q["psnr_db"] for q in curve], marker="o" if k == 0 else "v",
                color=colour, linewidth=2 if k == 0 else 1.3, label=f"facecast {label}")
        ax.axhline(unq[label], color=colour, linestyle=":", linewidth=1,
                   label=f"facecast {label}, unquantised")
    # Each facecast point on the envelope: how many times its rate the others need.
    rows = result.get("envelope") or result["equal_psnr"]
    # Points at nearly the same rate (two models at one target): label the better one only.
    rows = [r for r in rows if not any(abs(o["facecast_kbps"] / r["facecast_kbps"] - 1) < 0.05
                                       and o["psnr_db"] > r["psnr_db"] for o in rows)]
    for i, row in enumerate(rows):
        label = "\n".join(f"{n.replace('lib', '')} \u00d7{row[f'{n}_ratio']:g}" for n in styles
                          if row.get(f"{n}_ratio"))
        if label:
            ax.annotate(label, (row["facecast_kbps"], row["psnr_db"]), textcoords="offset points",
                        xytext=(4, -30 - 8 * (i >= len(rows) - 2)), fontsize=6.5, va="top")
    ax.set_xscale("log")
    ax.set_xlabel("kbit/s (bytes written, headers included)")
    ax.set_ylabel("face-region PSNR (dB)")
    ax.set_title(f"GRID s1, {result['clips']} held-out clips, {result['crop'][0]}x{result['crop'][1]} "
                 f"face crop, 25 fps")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
