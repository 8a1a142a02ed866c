"""The design paper's Figure 4 on real data: a held-out frame rebuilt by the whole-face
model and by the multi-segment model (MAM), the segments outlined.

    facecast figure4 MODEL CORPUS -o docs/figure4.png [--whole-model W.fcm] [--kbps 2]

MODEL is a model built with ``--segments mam``. The whole-face panel is
``--whole-model`` (a model of the same clips without segments, its c cut to the
MAM's t) or, if none is given, the MAM's own whole-face part, which is the same
model ``--segments whole`` builds unless the segments own pixels
(``facecast.evaluation.segments``): the built-in ``mam``'s do, so it needs
``--whole-model``. The frame is the one with the widest-open
mouth (eyes open) in the first held-out clip (or ``--clip``/``--frame``). Top row: the face,
original | whole | MAM with the open segments outlined where the decoder drew
them; bottom row: the mouth, three times larger. ``--kbps R`` rebuilds both
through the stand-in quantiser of ``facecast eval segments`` at R kbit/s instead
of unquantised.
"""

from __future__ import annotations


import cv2
import numpy as np

from facecast.model.combined import Model, project, render
from facecast.model.segments import is_open, openness, render_with_segments, segment_weights
from facecast.corpus.reader import Corpus, held_out_corpus, iter_labelled_frames, video_rate
from facecast.errors import CorpusError, ModelError
from facecast.evaluation.segments import (first_components, need_whole_model, standin_plan,
                                    standin_quantise, standin_segment_weights)


def pick_frame(model: Model, corpus: Corpus, clip: str | None, frame: int | None):
    """(clip name, index, image, landmarks): the given frame, or the widest-open mouth of a clip."""
    if clip is None:
        clip = held_out_corpus(model, corpus, 1).clips[0].name
    chosen = [c for c in corpus.clips if c.name == clip]
    if not chosen:
        raise CorpusError(f"{corpus.root}: no clip {clip!r}")
    mouth = next((s for s in model.segments if s.name == "mouth"), model.segments[0])
    best, best_open = None, -np.inf
    for name, index, image, lm in iter_labelled_frames(Corpus(corpus.root, tuple(chosen)),
                                                         progress=False):
        if frame is not None:
            if index == frame:
                return name, index, image, lm
            continue
        # the widest-open mouth among frames with every segment open (eyes too)
        o = openness(mouth, lm) + (0.0 if all(is_open(model, lm)) else -10.0)
        if o > best_open:
            best, best_open = (name, index, image, lm), o
    if best is None:
        raise CorpusError(f"{corpus.root}: clip {clip!r} has no frame {frame} with landmarks")
    return best


def rebuild(model: Model, image: np.ndarray, lm: np.ndarray, kbps: float | None,
            whole_model: Model | None = None, fps: float = 25.0):
    """(whole, mam, landmarks of c, open flags) of one frame, unquantised or at ``kbps``."""
    pose, c = project(model, image, lm)
    flags = is_open(model, lm)
    wm = model if whole_model is None else whole_model
    pose_w, c_w = (pose, c) if whole_model is None else project(whole_model, image, lm)
    if kbps is None:
        cq = c
        whole = render(wm, pose_w, first_components(c_w, model.t_combined), image)
    else:
        n = max(int(model.meta.get("n_train") or 1), 1)
        share = [s.n_open / n for s in model.segments]
        var = [s.variances for s in model.segments]
        rel = standin_segment_weights(model)
        bits = kbps * 1000.0 / fps
        plan_w = standin_plan(wm.combined_variances, [], [], [], bits, use_segments=False)
        whole = render(wm, pose_w, standin_quantise(plan_w, c_w, [])[0], image)
        plan = standin_plan(model.combined_variances, var, rel, share, bits)
        cq = standin_quantise(plan, c, [None] * len(flags))[0]
    w = segment_weights(model, image, lm, pose, cq, flags)
    if kbps is not None:
        w = standin_quantise(plan, cq, w)[1]
    mam = render_with_segments(model, pose, cq, w, image)
    flags = [x is not None for x in w]
    return whole, mam, model.renderer.landmarks(pose, cq), flags


def outline_segments(image: np.ndarray, model: Model, lm_c: np.ndarray, flags, scale: int = 1,
                     origin=(0, 0)) -> np.ndarray:
    out = image.copy()
    for seg, flag in zip(model.segments, flags):
        if not flag:
            continue
        pts = (seg.mesh @ lm_c)[list(seg.outline)] - np.asarray(origin, float)
        poly = np.round(pts * scale * 16).astype(np.int32)
        cv2.polylines(out, [poly], True, (0, 0, 0), 1, cv2.LINE_AA, 4)
    return out


def crop(image: np.ndarray, box, scale: int = 1) -> np.ndarray:
    x0, y0, x1, y1 = box
    part = image[y0:y1, x0:x1]
    if scale == 1:
        return part
    return cv2.resize(part, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def _box(points: np.ndarray, pad: int, shape) -> tuple[int, int, int, int]:
    x0, y0 = np.floor(points.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(points.max(axis=0)).astype(int) + pad
    return max(x0, 0), max(y0, 0), min(x1, shape[1]), min(y1, shape[0])


def figure4(model: Model, corpus: Corpus, output: str, kbps: float | None = None,
            clip: str | None = None, frame: int | None = None,
            whole_model: Model | None = None) -> dict:
    """Write the picture; returns which frame it shows."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not model.segments:
        raise ModelError("figure4: the model has no segments; build it with --segments mam")
    need_whole_model(model, whole_model, "figure4")
    if whole_model is not None and whole_model.segments:
        raise ModelError("figure4: --whole-model must be a model without segments")
    name, index, image, lm = pick_frame(model, corpus, clip, frame)
    whole, mam, lm_c, flags = rebuild(model, image, lm, kbps, whole_model,
                                      fps=float(video_rate(corpus.clip(name))))
    face = _box(lm, 6, image.shape)
    mouth = _box(lm[48:68], 8, image.shape)
    zoom = 3
    mam_face = outline_segments(crop(mam, face), model, lm_c, flags, 1, face[:2])
    mam_mouth = crop(mam, mouth, zoom)
    panels = [("original", crop(image, face), crop(image, mouth, zoom)),
              ("whole face model", crop(whole, face), crop(whole, mouth, zoom)),
              ("multi-segment (MAM), segments outlined", mam_face, mam_mouth)]
    fig, axes = plt.subplots(2, 3, figsize=(10.5, 6.6),
                             gridspec_kw={"height_ratios": [face[3] - face[1], (mouth[3] - mouth[1]) * zoom
                                                            * (face[2] - face[0]) / ((mouth[2] - mouth[0]) * zoom)]})
    for col, (title, top, bottom) in enumerate(panels):
        axes[0, col].imshow(top)
        axes[0, col].set_title(title, fontsize=10)
        axes[1, col].imshow(bottom)
        for ax in axes[:, col]:
            ax.set_xticks([])
            ax.set_yticks([])
    rate = "unquantised" if kbps is None else f"{kbps:g} kbit/s (stand-in quantiser)"
    fig.suptitle(f"GRID s1 held-out clip {name}, frame {index}, {rate}; "
                 f"bottom: the mouth x{zoom} (not outlined)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(output, dpi=110)
    plt.close(fig)
    return {"clip": name, "frame": index, "output": str(output), "kbps": kbps,
            "open": {s.name: f for s, f in zip(model.segments, flags)}}
