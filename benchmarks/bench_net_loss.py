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


# No loss, 10% independent loss, and loss in bursts of 5 packets (about 10% overall),
# as net.receiver.LossModel's (rate, burst).
LOSSES = {"none": None, "random10": (0.10, 1), "burst5": (0.10, 5)}


def main(argv=None) -> int:
    args = _parse_args(argv)

    from facecast.model.modelio import load_model
    from facecast.evaluation.codec import clip_params, held_out_corpus
    from facecast.corpus.reader import open_corpus
    from facecast.plugins.interpolation import interpolators
    from facecast.progress import track

    need_corpus(Path(args.corpus))
    configs = [tuple(float(v) for v in text.split(":")) for text in args.configs]
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(args.corpus), args.clips)
    plugins = list(interpolators)
    tally = _Tally()
    started = time.perf_counter()
    for item in track(list(clip_params(model, corpus)), "clips"):
        faces = _ClipFaces(model, item)
        for config in configs:
            _play_config(model, item, faces, config, plugins, args, tally)
    result = {"model": args.model, "model_id": model.model_id,
              "clips": args.clips, "jitter_frames": args.jitter, "seeds": args.seeds,
              "configs": _config_entries(configs, plugins, tally)}
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["machine"] = "shared 2-core machine, loaded by other jobs"
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"net_loss-jitter{args.jitter}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


def _parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "out" / "m100-codec.fcm"))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=8, help="held-out clips (default 8)")
    ap.add_argument("--configs", nargs="+", default=["2:0.52", "2:0.2", "2:0.04", "4:0.04"],
                    help="KBPS:INTRA_SECONDS pairs (intra 0.04 s: every frame intra)")
    ap.add_argument("--jitter", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=3, help="loss patterns per clip")
    return ap.parse_args(argv)


class _Tally:
    """Sums over clips, by (config, loss name, plugin name) and by config."""

    def __init__(self):
        self.pools: dict[tuple, list] = {}            # key -> [face sse, face count]
        self.counts: dict[tuple, dict] = {}           # key -> frames, concealed, lost, packets
        self.rates: dict[tuple, list] = {}            # config -> [(stream bytes, periods)]


class _ClipFaces:
    """One clip's frames by pts, and the face error of a parameter vector drawn onto one."""

    def __init__(self, model, item):
        from facecast.model.regions import region_masks

        seq = item.sequence
        self.model = model
        self.images = {int(p): (img, lm) for p, img, lm in zip(seq.pts, item.images, item.landmarks)}
        self.masks = {p: region_masks(lm, img.shape[:2])["face"] for p, (img, lm) in self.images.items()}

    def error(self, pts: int, v: np.ndarray) -> tuple[float, int]:
        """Face SSE and value count of vector v rendered onto frame pts (as ErrorPool)."""
        model = self.model
        image, _ = self.images[pts]
        out = model.renderer.render(v[:4], np.concatenate([v[4:], np.zeros(model.t_combined - len(v) + 4)]),
                                    image)
        diff = image.astype(np.float32) - out.astype(np.float32)
        sq = (diff * diff).sum(axis=2)
        return float(sq[self.masks[pts]].sum()), int(self.masks[pts].sum()) * 3


def _play_config(model, item, faces: _ClipFaces, config: tuple, plugins: list, args,
                 tally: _Tally) -> None:
    """Encode one clip at one (kbps, intra) and play it under every loss and plugin."""
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.net.loopback import reference_decode

    kbps, intra = config
    seq = item.sequence
    settings, sched = plan_two_pass(model, kbps, seq, 25, intra_seconds=intra,
                                    frames_per_packet=1)
    encoder, packets = encode_all(settings, seq.frames(), sched)
    size = encoder.header_bytes + sum(len(p) for p in packets)
    tally.rates.setdefault(config, []).append((size, seq.n_periods))
    # A frame shown unconcealed is the decoded frame itself, whatever the loss or
    # plugin: its error is computed once, from the lossless decode.
    decoded = reference_decode(settings.header, packets, model)
    exact = {p: faces.error(p, v) for p, v in decoded.items() if p in faces.images}
    for loss_name, loss in LOSSES.items():
        seeds = [0] if loss is None else range(args.seeds)
        # Without loss every plugin shows the decoded frames themselves: measure once.
        for plugin in (plugins[:1] if loss is None else plugins):
            key = (config, loss_name, plugin.name)
            pool = tally.pools.setdefault(key, [0.0, 0])
            c = tally.counts.setdefault(key, {"frames": 0, "concealed": 0, "lost": 0, "packets": 0})
            for seed in seeds:
                model_loss = None if loss is None else _loss_model(loss, item.clip.name, seed)
                _play_and_pool(model, settings, packets, plugin, model_loss, args.jitter, faces,
                               exact, pool, c)


def _loss_model(loss: tuple[float, int], clip_name: str, seed: int) -> AfterFirst:
    """The loss pattern ``seed`` of a clip, sparing its first packet."""
    from facecast.net.receiver import LossModel

    return AfterFirst(LossModel(loss[0], loss[1], seed=zlib.crc32(clip_name.encode()) + seed))


def _play_and_pool(model, settings, packets, plugin, model_loss, jitter: int, faces: _ClipFaces,
                   exact: dict, pool: list, c: dict) -> None:
    """Play the packets once through the player on a virtual clock; pool its face errors."""
    from facecast.player.offline import simulate

    samples, stats = simulate(settings.header, packets, model, plugin, model_loss,
                              jitter_frames=jitter)
    c["lost"] += stats["simulated_drops"]
    c["packets"] += len(packets)
    for smp in samples:
        pts = int(round(smp.stream_time))
        if pts not in faces.images:
            continue
        if not smp.concealed and pts in exact:
            sse, n = exact[pts]
        else:
            sse, n = faces.error(pts, smp.frame.vector)
        pool[0] += sse
        pool[1] += n
        c["frames"] += 1
        c["concealed"] += smp.concealed


def _config_entries(configs: list[tuple], plugins: list, tally: _Tally) -> dict:
    """Per (kbps, intra): the rate, and per plugin the face PSNR with and without loss."""
    from facecast.model.regions import psnr_from_mse

    entries = {}
    for config in configs:
        kbps, intra = config
        size = sum(s for s, _ in tally.rates[config])
        periods = sum(p for _, p in tally.rates[config])
        entry = {"kbps_target": kbps, "intra_s": intra, "intra_frames": max(1, int(intra * 25 + 0.5)),
                 "kbps": round(8 * size * 25 / periods / 1000, 3), "plugins": {}}
        none = tally.pools[(config, "none", plugins[0].name)]
        base = psnr_from_mse(none[0] / none[1])
        entry["psnr_no_loss_db"] = round(base, 3)
        for plugin in plugins:
            row = {"psnr_no_loss_db": round(base, 3)}
            for loss_name in ("random10", "burst5"):
                key = (config, loss_name, plugin.name)
                psnr = psnr_from_mse(tally.pools[key][0] / tally.pools[key][1])
                c = tally.counts[key]
                row[loss_name] = {"psnr_db": round(psnr, 3), "drop_db": round(base - psnr, 3),
                                  "loss_rate": round(c["lost"] / c["packets"], 4),
                                  "concealed_share": round(c["concealed"] / max(c["frames"], 1), 4)}
            entry["plugins"][plugin.name] = row
        entries[f"{kbps:g}kbps-intra{intra:g}s"] = entry
    return entries


if __name__ == "__main__":
    sys.exit(main())
