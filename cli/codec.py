"""The codec's commands: ``facecast encode``, ``facecast decode`` and ``facecast eval codec``.

``facecast/cli.py`` registers them: ``add_commands(subparsers)`` adds ``encode`` and
``decode``; ``add_eval_codec(eval_subparsers)`` adds ``codec`` under ``eval``.

A **parameter file** is an ``.npz`` (numpy's zip of ``.npy`` arrays, read with
``allow_pickle=False``) holding ``pose`` (n, 4) float64 (a, b, tx, ty per frame),
``c`` (n, t) float64 (the combined weights), ``fps`` (a float, or [num, den]) and,
optionally, ``pts`` (n,) int64, strictly increasing frame indices (default 0..n-1).
``facecast encode --save-params`` writes one from a corpus clip.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from facecast.cli.args import emit, frame_size, frames_per_packet, interval_seconds, kbit_rate, number_in, positive_int
from facecast.cli.batch import SCHEDULER_HELP, scheduler_client
from facecast.model.segments import owns_pixels
from facecast.errors import ModelError
from facecast.model.clips import input_params
from facecast.params import FrameParams, ParamFileError, write_params


# ---------------------------------------------------------------- encode


def cmd_encode(args) -> int:
    from facecast.codec.bitstream import write_stream
    from facecast.codec.encoder import encode_all
    from facecast.model.modelio import load_model
    from facecast.codec.ratecontrol import plan_stream, plan_two_pass, window_bytes

    model = load_model(args.model)
    seq, name, item = input_params(model, Path(args.input), args.clip)
    rate, periods = seq.rate, seq.n_periods
    segments = getattr(model, "segments", ())
    if item is None and owns_pixels(model):
        raise ModelError(f"{args.input}: a parameter file carries no segment weights, and this "
                         "model's segments own the mouth (its whole-face part holds it at the "
                         "mean); encode a corpus clip (--clip), whose frames give the weights, "
                         "or use a whole-face model")
    if args.save_params:
        write_params(args.save_params, seq, model_id=model.model_id)
    if segments and item is None:
        print(f"facecast: warning: {args.input}: a parameter file carries no segment weights; "
              "the segments are sent closed (encode a corpus clip to send them)", file=sys.stderr)
    with_segments = bool(segments) and item is not None
    if with_segments:
        from facecast.model.segments import sequence_with_segments
        seq = sequence_with_segments(model, seq, item.images, item.landmarks)
    options = dict(intra_seconds=args.intra, frames_per_packet=args.frames_per_packet,
                   repeat_intra=args.repeat_intra)
    if args.one_pass:
        settings, schedule = plan_stream(model, args.kbps, rate, **options), {}
    else:
        settings, schedule = plan_two_pass(model, args.kbps, seq, rate, **options)
    if args.repeat_intra and settings.header.long_term is None:
        raise ModelError("--repeat-intra: this stream has no predicted packets to protect (one "
                         "packet per intra period); give --frames-per-packet, e.g. 1")
    encoder, packets = encode_all(settings, seq.frames(), schedule)
    if with_segments:
        # The segments code a residual on the render of the c the decoder holds: now
        # that it is known, recompute them against it and encode again with the same plan.
        decoded = {p: (r[:4], r[4:4 + settings.header.n_c]) for p, r in encoder.reconstructions.items()}
        seq = sequence_with_segments(model, seq, item.images, item.landmarks, decoded)
        encoder, packets = encode_all(settings, seq.frames(), schedule)
    size = write_stream(args.output, settings.header, packets)
    seconds = periods / float(rate)
    summary = {"stream": str(args.output), "input": name, "frames": len(seq.pose), "packets": len(packets),
               "bytes": size, "header_bytes": encoder.header_bytes,
               "kbps": round(8 * size / seconds / 1000, 4), "kbps_target": args.kbps,
               "max_kbps_any_second": round(8 * max(window_bytes(
                   encoder.header_bytes, packets, rate, encoder.header_time), default=0) / 1000, 4),
               "n_c": settings.header.n_c, "t_combined": model.t_combined,
               "dropped_frames": encoder.stats["dropped_frames"], "model_id": model.model_id}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.output}: {summary['frames']} frames of {name} in {size} bytes, "
              f"{summary['kbps']} kbit/s (target {args.kbps}), {settings.header.n_c} of "
              f"{model.t_combined} c components", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- decode


# The limits of ``facecast decode`` (spec/model.md, "Limits"): a hostile stream file can
# make it do no more than these allow, and its summary counts each time one held. (The
# stream file itself: a regular file of at most bitstream.MAX_STREAM_FILE_BYTES.)
MAX_GAP_SECONDS = 10.0      # a pts gap up to this long is filled by holding the last frame;
                            # a longer one re-anchors the output there, writing nothing for it
MAX_OUTPUT_FRAMES = 100_000  # frames written in all, held ones counted (67 min at 25 fps);
                             # the stream beyond them is not decoded
MAX_CANVAS_SIDE = 4096      # the canvas around the faces, each side, in pixels (as --size);
                            # a frame whose face alone is larger (an absurd pose) is skipped


def _regular_input(path, what: str) -> None:
    """A clear one-line error naming ``path`` unless it is a regular file (not a FIFO,
    a device such as /dev/zero, or a directory), checked without opening it."""
    import os
    import stat

    from facecast.files import file_kind
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ParamFileError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ParamFileError(f"{path}: the {what} must be a regular file, not {file_kind(st)}")


def _background(spec: str, size: tuple[int, int] | None) -> np.ndarray | None:
    if spec == "grey":
        return None if size is None else np.full((size[1], size[0], 3), 128, np.uint8)
    import cv2
    _regular_input(spec, "background image")
    image = cv2.imread(spec, cv2.IMREAD_COLOR)
    if image is None:
        raise ParamFileError(f"{spec}: cannot read the background image")
    if size is None and max(image.shape[:2]) > MAX_CANVAS_SIDE:
        raise ParamFileError(f"{spec}: the background image is {image.shape[1]}x{image.shape[0]}, "
                             f"larger than the canvas limit (MAX_CANVAS_SIDE = {MAX_CANVAS_SIDE}); "
                             "give --size")
    image = np.ascontiguousarray(image[:, :, ::-1])
    if size is not None:
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def decode_stream(model, path, max_frames: int | None = None,
                  stats: dict | None = None) -> tuple[object, list, list[str]]:
    """(header, decoded frames in pts order, messages of rejected packets) of a stream file;
    with ``max_frames``, decoding stops once that many frames are decoded (the number of
    packets left is ``stats["packets_not_decoded"]``)."""
    from facecast.codec.bitstream import Decoder, read_stream
    from facecast.errors import BitstreamError

    header, packets = read_stream(path)
    decoder = Decoder(header, model)
    frames, problems = [], []
    if stats is not None:
        stats["packets_not_decoded"] = 0
    for k, data in enumerate(packets):
        if max_frames is not None and len(frames) >= max_frames:
            if stats is not None:
                stats["packets_not_decoded"] = len(packets) - k
            break
        try:
            frames += decoder.decode(data)
        except BitstreamError as exc:
            problems.append(f"packet {k}: {exc}")
    return header, frames, problems


def _face_box(renderer, model, frame) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) of a frame's landmarks, or None if its face is absurd: not finite, or
    larger than the largest canvas."""
    c = np.concatenate([frame.c, np.zeros(model.t_combined - len(frame.c))])
    with np.errstate(all="ignore"):
        lm = renderer.landmarks(frame.pose, c)
        lo, hi = lm.min(axis=0), lm.max(axis=0)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
            and np.all(hi - lo <= MAX_CANVAS_SIDE) and np.all(np.abs(lo) < 2.0**52)):
        return None
    return lo, hi


def _decode_canvas(args, stream, good: list, counts: dict) -> tuple[np.ndarray, np.ndarray]:
    """(background, shift of every pose into it): --background / --size, or a canvas around
    every decoded face with 16 px of margin, at most MAX_CANVAS_SIDE a side (centred on
    the median face if the faces spread wider)."""
    background = _background(args.background, args.size)
    if background is not None:
        return background, np.zeros(2)
    if not good:
        raise ParamFileError(f"{stream}: no decoded frame has a face within the canvas "
                             f"limit (MAX_CANVAS_SIDE = {MAX_CANVAS_SIDE} px): absurd poses")
    lo = np.floor(np.min([b[0] for b in good], axis=0)) - 16
    hi = np.ceil(np.max([b[1] for b in good], axis=0)) + 16
    if np.any(hi - lo > MAX_CANVAS_SIDE):
        counts["canvas_clamped"] = True
        centre = np.median([(b[0] + b[1]) / 2 for b in good], axis=0)
        side = np.minimum(hi - lo, MAX_CANVAS_SIDE)
        lo = np.floor(centre - side / 2)
        hi = lo + side
    w, h = (int(v) + (int(v) % 2) for v in (hi - lo))
    w, h = min(w, MAX_CANVAS_SIDE), min(h, MAX_CANVAS_SIDE)
    return np.full((h, w, 3), 128, np.uint8), -lo


def _rendered(model, frames, boxes, background, shift, max_gap: int, counts: dict):
    """The output frames: each decoded frame rendered, a short gap held on the last frame,
    a gap over ``max_gap`` re-anchored (nothing written for it), an absurd pose replaced by
    the last frame, and nothing beyond MAX_OUTPUT_FRAMES (each case counted)."""
    from facecast.player.renderers import renderers

    renderer = renderers.get("model")
    last, previous_pts, written = None, None, 0
    for f, box in zip(frames, boxes):
        if written >= MAX_OUTPUT_FRAMES:
            counts["frames_beyond_limit"] += 1
            continue
        if previous_pts is not None:
            gap = f.pts - previous_pts - 1
            if gap > max_gap:                 # re-anchor: the missing frames are not written
                counts["gaps_reanchored"] += 1
                counts["frames_not_held"] += gap
                gap = 0
            for _ in range(min(gap, MAX_OUTPUT_FRAMES - written)):    # hold the last frame
                written += 1
                yield last
            if written >= MAX_OUTPUT_FRAMES:
                counts["frames_beyond_limit"] += 1
                continue
        previous_pts = f.pts
        if box is None:                       # an absurd pose: the last frame stands in
            last = background.copy() if last is None else last
        else:
            pose = np.array(f.pose, dtype=np.float64)
            pose[2:] += shift
            last = renderer.render(model, FrameParams(f.pts, pose, f.c, f.segments), background)
        written += 1
        yield last


def cmd_decode(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.player.mp4 import write_mp4

    for path, what in ((args.model, "model file"), (args.stream, "stream file")):
        _regular_input(path, what)
    model = load_model(args.model)
    decoding = {}
    header, frames, problems = decode_stream(model, args.stream, MAX_OUTPUT_FRAMES, decoding)
    for p in problems:
        print(f"facecast: warning: {args.stream}: {p}", file=sys.stderr)
    if decoding["packets_not_decoded"]:
        print(f"facecast: warning: {args.stream}: {decoding['packets_not_decoded']} packets not "
              f"decoded: the output is at its limit of {MAX_OUTPUT_FRAMES:,} frames "
              "(MAX_OUTPUT_FRAMES)", file=sys.stderr)
    if not frames:
        raise ParamFileError(f"{args.stream}: no frame could be decoded")
    boxes = [_face_box(model.renderer, model, f) for f in frames]
    good = [b for b in boxes if b is not None]
    counts = {"poses_skipped": len(boxes) - len(good), "gaps_reanchored": 0, "frames_not_held": 0,
              "canvas_clamped": False, "frames_beyond_limit": 0,
              "packets_not_decoded": decoding["packets_not_decoded"]}
    from facecast.model.plate import plate_of
    plate = plate_of(model)
    if plate is not None and args.background == "grey" and args.size is None:
        background, shift = plate.image, np.zeros(2)     # the talker in their frame
    else:
        background, shift = _decode_canvas(args, args.stream, good, counts)
    rate = float(header.rate)
    n = write_mp4(args.output, _rendered(model, frames, boxes, background, shift,
                                         int(MAX_GAP_SECONDS * rate), counts), fps=rate)
    summary = {"output": str(args.output), "frames": n, "fps": rate, "decoded": len(frames),
               "packets_rejected": len(problems), **counts,
               "limits": {"MAX_GAP_SECONDS": MAX_GAP_SECONDS, "MAX_OUTPUT_FRAMES": MAX_OUTPUT_FRAMES,
                          "MAX_CANVAS_SIDE": MAX_CANVAS_SIDE}}
    notes = "".join(f", {v} {k.replace('_', ' ')}" for k, v in counts.items()
                    if v and not isinstance(v, bool))
    if counts["canvas_clamped"]:
        notes += f", canvas clamped to {MAX_CANVAS_SIDE} px"
    print(f"{args.output}: {n} frames at {rate:g} fps, {len(frames)} decoded, "
          f"{len(problems)} packets rejected{notes}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    return 0


# ---------------------------------------------------------------- eval codec


def cmd_eval_codec(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.evaluation.codec import eval_codec, training_sample
    from facecast.corpus.reader import open_corpus

    model = load_model(args.model)
    corpus = open_corpus(args.corpus)
    fitting = None
    if args.track:
        from facecast.cli.track import fitting_for
        fitting = fitting_for(model, args.model, corpus, progress=not args.quiet)
    sample = training_sample(model, corpus, args.training_clips) if args.plan == "training" else None
    with scheduler_client(args.scheduler) as client:
        result = eval_codec(model, corpus, args.kbps, held_out=not args.all_clips,
                            clips=args.clips, plan=args.plan, training_sample=sample,
                            intra_seconds=args.intra, frames_per_packet=args.frames_per_packet,
                            progress=not args.quiet, fitting=fitting, client=client)
    emit(result, args.json)
    return 0


# ---------------------------------------------------------------- registration


def _stream_options(p) -> None:
    p.add_argument("--kbps", type=kbit_rate, required=True, help="target rate in kbit/s, headers included")
    p.add_argument("--intra", type=interval_seconds, default=0.5,
                   help="seconds between intra frames, where a late receiver can start (default 0.5)")
    p.add_argument("--frames-per-packet", type=frames_per_packet, default=None,
                   help="1..16; default one packet per intra period (latency = its length)")


def cmd_compact(args) -> int:
    import os

    from facecast.model.compact import save_compact
    from facecast.model.modelio import load_model

    plate_corpus = None
    if args.plate is not None:
        from facecast.corpus.reader import open_corpus
        plate_corpus = open_corpus(args.plate)
    model_id = save_compact(load_model(args.model), args.output, args.components, plate_corpus)
    print(f"{args.output}: codec model {model_id}, {os.path.getsize(args.output):,} bytes, "
          f"from {args.model}{' with a background plate' if plate_corpus else ''}", file=sys.stderr)
    return 0


def add_commands(subparsers) -> None:
    """Register ``encode``, ``decode`` and ``compact`` on the top-level subparsers."""
    p = subparsers.add_parser("compact", help="write the codec model of a model file (float16 folded "
                                              "basis, under 4 MB) for senders and receivers")
    p.add_argument("model", help="a full model file (facecast build)")
    p.add_argument("-o", "--output", required=True, help="codec model file to write")
    p.add_argument("--components", type=positive_int, default=None,
                   help="keep only the first N combined parameters (default all)")
    p.add_argument("--plate", metavar="CORPUS", default=None,
                   help="carry a background plate (the training frame nearest the mean shape) "
                        "from CORPUS, the corpus the model was built from")
    p.set_defaults(func=cmd_compact)

    p = subparsers.add_parser("encode", help="encode parameters (a corpus clip or a parameter file) "
                                             "into a stream file")
    p.add_argument("model", help="a model file, or a codec model (facecast compact)")
    p.add_argument("input", help="a corpus folder (its landmarks give the parameters) or a .npz "
                                 "parameter file (pose, c, fps[, pts])")
    p.add_argument("-o", "--output", required=True, help="stream file to write (.fcs)")
    _stream_options(p)
    p.add_argument("--repeat-intra", type=number_in(0, 126, "packets", kind=int), default=0, metavar="N",
                   help="send each intra packet again after the N-th packet that follows it "
                        "(0: never): for links losing more than about 10%% of packets, or in "
                        "bursts (README \"Loss\"); N below the packets between intra packets")
    p.add_argument("--clip", default=None,
                   help="which clip of a corpus folder (default: the first; taken as 25 fps, as GRID)")
    p.add_argument("--one-pass", action="store_true",
                   help="plan from the model alone and limit the rate packet by packet, as a live "
                        "encoder must (default: two-pass, planned from the input itself)")
    p.add_argument("--save-params", default=None, help="also write the parameters encoded, as .npz")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_encode)

    p = subparsers.add_parser("decode", help="decode a stream file and render it to an mp4")
    p.add_argument("model")
    p.add_argument("stream")
    p.add_argument("-o", "--output", required=True, help="mp4 to write")
    p.add_argument("--background", default="grey",
                   help="'grey' (flat 128, the default) or an image file to render the face onto; "
                        "a codec model with a background plate draws into its plate unless "
                        "--background or --size is given")
    p.add_argument("--size", type=frame_size, default=None,
                   help="frame size WxH in the stream's coordinates (e.g. 360x288 for GRID); default: "
                        "the model's plate, a crop around the decoded faces, or the background image's size")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary: frames written, decoded, and what each limit did")
    p.set_defaults(func=cmd_decode)


def add_eval_codec(eval_subparsers) -> None:
    """Register ``codec`` under ``facecast eval``."""
    e = eval_subparsers.add_parser("codec", help="encode every held-out clip at a rate, decode, "
                                                 "and measure rate and face PSNR")
    e.add_argument("model")
    e.add_argument("corpus")
    _stream_options(e)
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("--clips", type=positive_int, default=None, help="only the first N held-out clips")
    e.add_argument("--all-clips", action="store_true", help="include the clips the model was trained on")
    e.add_argument("--plan", choices=["two-pass", "training"], default="two-pass",
                   help="two-pass: each clip planned from itself (default); training: one plan "
                        "from training clips, live rate limiter")
    e.add_argument("--training-clips", type=positive_int, default=10,
                   help="training clips for --plan training (default 10)")
    e.add_argument("--track", action="store_true", help="track each clip's video (facecast track) instead of using its landmarks")
    e.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="each clip a task: " + SCHEDULER_HELP)
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_eval_codec)
