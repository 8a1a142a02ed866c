"""Face PSNR under packet loss, per interpolation plugin and intra interval (issue 5, point 6).

For each held-out GRID clip: project it with the model (corpus landmarks), encode
it two-pass at --kbps with one frame per packet, and play it through the
player's own Receiver and Timeline on a virtual clock (player/offline.py: the
publisher's schedule, 0.5 ms delivery, a 3-frame jitter buffer), with no loss,
10% independent loss, and loss in bursts of 5 packets (about 10% overall).
Each output frame is rendered onto the original frame and the face PSNR pooled
over all clips (as ``facecast eval codec``). The first packet of a clip is never
dropped: joining is the late-join benchmark's subject.

    python benchmarks/bench_net_loss.py [--model out/m100-codec.fcm] [--clips 8] [--jitter 3]
        [--configs 2:0.52 2:0.2 2:0.04 4:0.04]

Prints one JSON object and writes out/bench/net_loss-jitterJ.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zlib
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402

import numpy as np  # noqa: E402


class AfterFirst:
    """A loss model that never drops the first packet (the clip's opening intra)."""

    def __init__(self, inner):
        self.inner = inner

    def drop(self, envelope) -> bool:
        return envelope.counter > 0 and self.inner.drop(envelope)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "out" / "m100-codec.fcm"))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=8, help="held-out clips (default 8)")
    ap.add_argument("--configs", nargs="+", default=["2:0.52", "2:0.2", "2:0.04", "4:0.04"],
                    help="KBPS:INTRA_SECONDS pairs (intra 0.04 s: every frame intra)")
    ap.add_argument("--jitter", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=3, help="loss patterns per clip")
    args = ap.parse_args(argv)

    from facecast.model.modelio import load_model
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.evaluation.codec import clip_params, held_out_corpus
    from facecast.corpus.reader import open_corpus
    from facecast.model.regions import psnr_from_mse, region_masks
    from facecast.net.loopback import reference_decode
    from facecast.net.receiver import LossModel
    from facecast.player.offline import simulate
    from facecast.plugins.interpolation import interpolators
    from facecast.progress import track

    need_corpus(Path(args.corpus))
    configs = [tuple(float(v) for v in text.split(":")) for text in args.configs]
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(args.corpus), args.clips)
    renderer = model.renderer
    plugins = list(interpolators)
    losses = {"none": None, "random10": (0.10, 1), "burst5": (0.10, 5)}
    pools: dict[tuple, list] = {}            # key -> [face sse, face count]
    counts: dict[tuple, dict] = {}
    rates: dict[tuple, list] = {}
    started = time.perf_counter()
    for item in track(list(clip_params(model, corpus)), "clips"):
        seq = item.sequence
        images = {int(p): (img, lm) for p, img, lm in zip(seq.pts, item.images, item.landmarks)}
        masks = {p: region_masks(lm, img.shape[:2])["face"] for p, (img, lm) in images.items()}

        def face_error(pts: int, v: np.ndarray) -> tuple[float, int]:
            """Face SSE and value count of vector v rendered onto frame pts (as ErrorPool)."""
            image, _ = images[pts]
            out = renderer.render(v[:4], np.concatenate([v[4:], np.zeros(model.t_combined - len(v) + 4)]),
                                  image)
            diff = image.astype(np.float32) - out.astype(np.float32)
            sq = (diff * diff).sum(axis=2)
            return float(sq[masks[pts]].sum()), int(masks[pts].sum()) * 3

        for config in configs:
            kbps, intra = config
            settings, sched = plan_two_pass(model, kbps, seq, 25, intra_seconds=intra,
                                            frames_per_packet=1)
            encoder, packets = encode_all(settings, seq.frames(), sched)
            size = encoder.header_bytes + sum(len(p) for p in packets)
            rates.setdefault(config, []).append((size, seq.n_periods))
            # A frame shown unconcealed is the decoded frame itself, whatever the loss or
            # plugin: its error is computed once, from the lossless decode.
            decoded = reference_decode(settings.header, packets, model)
            exact = {p: face_error(p, v) for p, v in decoded.items() if p in images}
            for loss_name, loss in losses.items():
                seeds = [0] if loss is None else range(args.seeds)
                # Without loss every plugin shows the decoded frames themselves: measure once.
                for plugin in (plugins[:1] if loss is None else plugins):
                    key = (config, loss_name, plugin.name)
                    pool = pools.setdefault(key, [0.0, 0])
                    c = counts.setdefault(key, {"frames": 0, "concealed": 0, "lost": 0, "packets": 0})
                    for seed in seeds:
                        model_loss = None if loss is None else AfterFirst(
                            LossModel(loss[0], loss[1], seed=zlib.crc32(item.clip.name.encode()) + seed))
                        samples, stats = simulate(settings.header, packets, model, plugin, model_loss,
                                                  jitter_frames=args.jitter)
                        c["lost"] += stats["simulated_drops"]
                        c["packets"] += len(packets)
                        for smp in samples:
                            pts = int(round(smp.stream_time))
                            if pts not in images:
                                continue
                            if not smp.concealed and pts in exact:
                                sse, n = exact[pts]
                            else:
                                sse, n = face_error(pts, smp.vector)
                            pool[0] += sse
                            pool[1] += n
                            c["frames"] += 1
                            c["concealed"] += smp.concealed
    result = {"model": args.model, "model_id": model.model_id,
              "clips": args.clips, "jitter_frames": args.jitter, "seeds": args.seeds, "configs": {}}
    for config in configs:
        kbps, intra = config
        size = sum(s for s, _ in rates[config])
        periods = sum(p for _, p in rates[config])
        entry = {"kbps_target": kbps, "intra_s": intra, "intra_frames": max(1, int(intra * 25 + 0.5)),
                 "kbps": round(8 * size * 25 / periods / 1000, 3), "plugins": {}}
        base = psnr_from_mse(pools[(config, "none", plugins[0].name)][0] /
                             pools[(config, "none", plugins[0].name)][1])
        entry["psnr_no_loss_db"] = round(base, 3)
        for plugin in plugins:
            row = {"psnr_no_loss_db": round(base, 3)}
            for loss_name in ("random10", "burst5"):
                key = (config, loss_name, plugin.name)
                psnr = psnr_from_mse(pools[key][0] / pools[key][1])
                c = counts[key]
                row[loss_name] = {"psnr_db": round(psnr, 3), "drop_db": round(base - psnr, 3),
                                  "loss_rate": round(c["lost"] / c["packets"], 4),
                                  "concealed_share": round(c["concealed"] / max(c["frames"], 1), 4)}
            entry["plugins"][plugin.name] = row
        result["configs"][f"{kbps:g}kbps-intra{intra:g}s"] = entry
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["machine"] = "shared 2-core machine, loaded by other jobs"
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"net_loss-jitter{args.jitter}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
