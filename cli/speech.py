"""The speech commands of the facecast CLI: align, inventory, say, eval synth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from facecast.cli.args import UsageError, emit, number_in, positive_int


CACHE = "out/speech/cache"


_rate = number_in(0.1, 10, "a speaking rate")


interval_seconds = number_in(0, 60, "seconds")


def cmd_align(args) -> int:
    from facecast.corpus.reader import open_corpus
    from facecast.speech.align import align_corpus
    from facecast.speech.lipcheck import bilabial_shares

    if args.method == "even-split" and (args.hmm or args.save_hmm):
        raise UsageError("align: --hmm and --save-hmm go with an HMM method, not --method even-split")
    corpus = open_corpus(args.corpus, clips=args.clips)
    if args.method == "even-split":
        from facecast.speech.align import write_even_split
        result = write_even_split(corpus, args.output)
    else:
        from facecast.speech.hmm import load_models
        models = None if args.hmm is None else load_models(args.hmm)
        result = align_corpus(corpus, args.output, cache=args.cache, progress=not args.quiet,
                              models=models, models_from=args.hmm or "", save_models=args.save_hmm,
                              rounds=args.rounds, mix_rounds=args.mix_rounds, n_mix=args.mixtures,
                              method=args.method)
    result.update(bilabial_shares(corpus, args.output))
    emit(result, args.json)
    return 0


def _held_out_choice(model, corpus, all_clips: bool):
    from facecast.corpus.reader import Corpus
    from facecast.errors import CorpusError

    if all_clips:
        return corpus
    trained = set(model.meta.get("clips", []))
    clips = tuple(c for c in corpus.clips if c.name in trained)
    if not clips:
        raise CorpusError(f"{corpus.root}: none of the model's training clips is in the corpus; "
                          f"pass --all-clips to build the inventory from every clip")
    return Corpus(corpus.root, clips)


def cmd_inventory(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.speech.inventory import build_inventory, save_inventory

    model = load_model(args.model)
    corpus = _held_out_choice(model, open_corpus(args.corpus), args.all_clips)
    inv = build_inventory(model, corpus, args.align, cache=args.cache, progress=not args.quiet)
    save_inventory(inv, args.output)
    print(f"{args.output}: {inv.n_units} units ({len(set(zip(inv.left, inv.phone, inv.right)))} "
          f"distinct triphones) from {len(inv.clips)} clips, {len(inv.c)} frames, model {inv.model_id}",
          file=sys.stderr)
    return 0


def cmd_say(args) -> int:
    import numpy as np

    from facecast.model.modelio import load_model
    from facecast.params import Sequence, write_params
    from facecast.speech.inventory import check_model, load_inventory
    from facecast.speech.synth import UnitIndex, synthesise
    from facecast.speech.timing import DurationModel, targets_from_file, targets_from_text
    from facecast.speech.video import write_video

    if args.output is None and args.params is None:
        raise UsageError("say: give -o OUT.mp4, --params OUT.npz, or both")
    if args.text is None and args.timing is None:
        raise UsageError("say: give the text to say, or --timing FILE")
    model = load_model(args.model)
    inv = load_inventory(args.inventory)
    check_model(inv, model, args.inventory)
    face = None
    if args.face is not None:
        from facecast.model.pointsets import model_points
        from facecast.speech.compose import check_same_units

        face_model, face_inv = load_model(args.face[0]), load_inventory(args.face[1])
        check_model(face_inv, face_model, args.face[1])
        if model_points(model) is None or model_points(face_model) is not None:
            raise UsageError("say: --face draws a region model (built with --points) over a "
                             "whole-face one: give the region model first, the whole face after --face")
        check_same_units(inv, face_inv, args.face[1])
        face = (face_model, face_inv)
    index = UnitIndex.of(inv)
    durations = DurationModel(inv)
    if args.timing is not None:
        targets = targets_from_file(args.timing, durations)
    else:
        def fallback(word, phones):
            print(f"facecast: warning: {word!r} is not in the dictionary; read letter by letter "
                  f"as {' '.join(phones)}", file=sys.stderr)
        targets = targets_from_text(args.text, durations, rate=args.rate, pause=args.pause,
                                    spell_unknown=args.spell_unknown, on_fallback=fallback)
    c, choice = synthesise(index, targets, base=index.background_level())
    pose = np.tile(inv.background_pose, (len(c), 1))
    if args.params:
        write_params(args.params, Sequence(pose, c, rate=inv.fps), model_id=model.model_id)
    if args.output:
        if face is None:
            frames = (model.renderer.render(pose[k], c[k], inv.background) for k in range(len(c)))
        else:
            from facecast.speech.compose import face_trajectory, render_composite

            face_model, face_inv = face
            face_c = face_trajectory(UnitIndex.of(face_inv), choice.units, targets, len(c))
            frames = (render_composite(face_model, face_inv.background_pose, face_c[k], model, c[k],
                                       face_inv.background) for k in range(len(c)))
        write_video(args.output, frames, inv.fps, audio=args.audio)
    levels = {lv: choice.levels.count(lv) for lv in dict.fromkeys(choice.levels)}
    print(f"{args.output or args.params}: {len(c)} frames, {len(targets)} phones "
          f"({', '.join(f'{n} {lv}' for lv, n in levels.items())}): "
          f"{' '.join(t.label for t in targets)}", file=sys.stderr)
    return 0


def cmd_eval_synth(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.errors import CorpusError
    from facecast.speech.inventory import load_inventory
    from facecast.speech.synth_eval import eval_synth, side_by_side

    model = load_model(args.model)
    inv = load_inventory(args.inventory)
    align = args.align or inv.meta.get("align")
    if not align or not Path(align).is_dir():
        raise CorpusError(f"{args.inventory}: no phone alignments to take the held-out timings from "
                          f"({align or 'none recorded'}); pass --align DIR")
    corpus = open_corpus(args.corpus)
    keep = {} if args.video else None
    result = eval_synth(model, inv, corpus, align, cache=args.cache, limit=args.clips,
                        render=not args.no_render, progress=not args.quiet, keep=keep,
                        include_inventory=args.include_inventory_clips)
    if args.video:
        result["video"] = side_by_side(model, corpus, keep, args.video, args.video_clips)
    if args.json:
        emit(result, True)
    else:
        emit({k: (json.dumps(v) if isinstance(v, dict) else v) for k, v in result.items()}, False)
    return 0


def add_commands(subparsers) -> None:
    """Add this area's top-level commands to the CLI."""
    p = subparsers.add_parser("align", help="phone-align a corpus inside its word boundaries (TextGrids)")
    p.add_argument("corpus")
    p.add_argument("-o", "--output", required=True, help="folder for <clip>.TextGrid")
    p.add_argument("--method", default="baum-welch", choices=["baum-welch", "viterbi", "even-split"],
                   help="HMM re-estimation (default baum-welch), or the even-split baseline (no HMM)")
    p.add_argument("--rounds", type=positive_int, default=6, help="rounds with one Gaussian per state (default 6)")
    p.add_argument("--mix-rounds", type=int, default=4, help="rounds with mixtures (default 4)")
    p.add_argument("--mixtures", type=positive_int, default=2, help="Gaussians per state in the end (default 2)")
    p.add_argument("--clips", type=positive_int, default=None, help="use only the first N clips")
    p.add_argument("--hmm", default=None,
                   help="align with these phone HMMs (from --save-hmm) instead of training on "
                        "the corpus: new sentences of a talker with the HMMs of its corpus")
    p.add_argument("--save-hmm", default=None, help="write the HMMs used to this file (.npz)")
    p.add_argument("--cache", default=CACHE, help=f"feature cache folder (default {CACHE})")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_align)

    p = subparsers.add_parser("inventory", help="the triphone inventory of aligned clips")
    p.add_argument("model")
    p.add_argument("corpus")
    p.add_argument("--align", required=True, help="folder of TextGrids from facecast align")
    p.add_argument("-o", "--output", required=True, help="inventory file to write (.npz)")
    p.add_argument("--all-clips", action="store_true",
                   help="use every clip (default: only the model's training clips, so that "
                        "the others stay held out for eval synth)")
    p.add_argument("--cache", default=CACHE, help=f"parameter cache folder (default {CACHE})")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_inventory)

    p = subparsers.add_parser("say", help="synthesise a talking face from text or timed phones")
    p.add_argument("model")
    p.add_argument("inventory")
    p.add_argument("text", nargs="?", default=None, help='what to say, e.g. "bin blue at f two now"')
    p.add_argument("-o", "--output", default=None, help="mp4 to write")
    p.add_argument("--params", default=None, help="also (or only) write the parameters (.npz) for facecast encode")
    p.add_argument("--timing", default=None, help="phone or word timings: a TextGrid or JSON file")
    p.add_argument("--audio", default=None, help="audio file to mux into the mp4")
    p.add_argument("--rate", type=_rate, default=1.0,
                   help="speaking rate for text (default 1; 2 = twice as fast); --timing is used as given")
    p.add_argument("--pause", type=interval_seconds, default=0.3, help="silence before and after, seconds (default 0.3)")
    p.add_argument("--spell-unknown", action="store_true",
                   help="read words missing from the dictionary letter by letter (else an error)")
    p.add_argument("--face", nargs=2, metavar=("FACE_MODEL", "FACE_INVENTORY"), default=None,
                   help="with a region MODEL (--points mouth): draw it over this whole-face model, "
                        "driven by the same units, so the jaw moves too (the inventories must "
                        "come from the same clips and TextGrids)")
    p.set_defaults(func=cmd_say)


def add_eval(eval_subparsers) -> None:
    """Add this area's `facecast eval ...` commands."""
    e = eval_subparsers.add_parser("synth", help="synthesise held-out sentences and compare with the recording")
    e.add_argument("model")
    e.add_argument("inventory")
    e.add_argument("corpus")
    e.add_argument("--align", default=None, help="TextGrids of the held-out clips (default: the inventory's)")
    e.add_argument("--clips", type=positive_int, default=None, help="only the first N held-out clips")
    e.add_argument("--no-render", action="store_true", help="skip mouth_nme and PSNR (no rendering)")
    e.add_argument("--include-inventory-clips", action="store_true",
                   help="also synthesise the clips the inventory was built from (default: held-out only)")
    e.add_argument("--video", default=None, help="also write real | synthesised of held-out clips to this mp4")
    e.add_argument("--video-clips", type=positive_int, default=4, help="clips in the video (default 4)")
    e.add_argument("--cache", default=CACHE, help=f"parameter cache folder (default {CACHE})")
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress")
    e.set_defaults(func=cmd_eval_synth)
