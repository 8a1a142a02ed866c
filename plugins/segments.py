"""Segment-model plugins: extra appearance models for parts of the face (design paper 5.2.1).

A multi-segment appearance model (MAM) codes a frame as ``d = {c, b_a^i}``: the
whole-face combined weights ``c`` plus, for each segment that is *open* in that
frame, the weights ``b_a^i`` of the segment's own appearance model. A segment
plugin only *declares* its segments; ``model/segments.py`` builds, projects and
renders them from the declaration, and the model file stores everything the
declaration decided (the mesh, the openness rule, the blend), so a decoder never
needs the plugin's code: a model file is data, never executable.

====================  ===================================================
name                  segments
====================  ===================================================
``whole`` (default)   none: the conventional single appearance model
``mam``               the mouth (outer-lip outline 48-59, open when the
                      inner lips 60-67 part; ``lips=0``: its inside only),
                      the lips of a closed mouth (``closed_mouth=0``: none)
                      and each eye (36-41, 42-47), the paper's MAM
====================  ===================================================

A segment (``SegmentSpec``) is:

* a **mesh**: points that are fixed linear combinations of the landmarks
  (``mesh`` (m, p): a row per mesh point). Most are landmarks themselves; a few
  are "virtual", e.g. a ring around an eye scaled out from its centre, so the
  segment's shape-normalised patch reaches past its outline and can be feathered;
* an **outline**: the mesh points (indices into the mesh rows) whose polygon is
  the segment; its pixels are the outline grown by ``feather`` pixels;
* an **openness rule**: open when the mean distance of the ``gap_pairs`` of
  landmarks over the distance of the ``width_pair`` exceeds ``threshold``
  (``threshold < 0``: always open); with ``closed``, the rule is turned round:
  the segment is in use ("open" to the codec: its weights are sent) when that
  ratio is at most ``threshold``, e.g. the lips of a closed mouth;
* its **appearance model**: shape-normalised to the mean of its mesh over the
  open training frames, scaled like the model's reference shape there (so a
  canonical reference magnifies the segments too) times ``scale``; a PCA of
  those frames keeps ``variance`` of the variance, at most ``max_modes`` modes;
* its **blend**: alpha ramps from 0 at the patch's edge to 1 at ``feather``
  pixels inside (a distance transform), so the segment lies over the whole-face
  render with no seam;
* its **importance**: how much an error in its pixels counts against the same
  error elsewhere in the face when rate control shares the bits (1: plain face
  MSE; above 1 spends more on the segment, for the regions viewers look at);
* whether it **owns** its pixels: if so, the whole-face appearance model holds
  the pixels inside its outline at their mean (ramping over ``feather`` pixels)
  and leaves them to the segments, so c does not describe what they describe.
  Only for a region that owning segments cover in every frame (an open mouth
  and a closed one together): the build checks it.

A third-party plugin is an object with ``name``, ``defaults`` (a dict of float
parameters) and ``segments(n_landmarks, **params) -> list[SegmentSpec]``,
registered under the entry-point group ``facecast.segment_models``; see
``examples/facecast-teeth-segment``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from facecast.errors import PluginError
from facecast.plugins.registry import Registry

# iBUG 68-point indices.
INNER_LIP = tuple(range(60, 68))
OUTER_LIP = tuple(range(48, 60))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))


@dataclass(frozen=True)
class SegmentSpec:
    """One segment as a plugin declares it (see the module docstring)."""

    name: str
    mesh: np.ndarray                        # (m, p): mesh point j = mesh[j] @ landmarks
    outline: tuple[int, ...]                # mesh rows whose polygon is the segment
    gap_pairs: tuple[tuple[int, int], ...]  # landmark pairs measuring the opening
    width_pair: tuple[int, int]             # landmark pair that normalises it
    threshold: float                        # open when mean gap / width > threshold
    feather: float = 3.0                    # blend ramp, reference pixels
    variance: float = 0.95                  # fraction kept by the segment's PCA
    max_modes: int = 40
    scale: float = 1.0                      # extra magnification of the segment's reference
    # True: the modes code the residual on the whole-face render (zero weights give the
    # whole-face model's pixels); False: the paper's replacement (zero weights give the
    # segment's mean appearance).
    predict: bool = True
    # True: in use when mean gap / width <= threshold (a closed mouth's lips), not above it.
    closed: bool = False
    # Weight of this segment's pixel error in rate control (1: plain face MSE).
    importance: float = 1.0
    # True: the whole-face appearance model leaves the pixels inside the outline to the
    # segments (it holds them at their mean), so c spends nothing re-describing them.
    # Only for a region some owning segment covers in every frame (the mam's mouth and
    # closed mouth); the build refuses it otherwise.
    owns: bool = False


class SegmentModel(Protocol):
    """What a segment-model plugin provides."""

    name: str
    defaults: Mapping[str, float]

    def segments(self, n_landmarks: int, **params: float) -> list[SegmentSpec]:
        """The segments of a model with ``n_landmarks`` landmarks (empty: none)."""
        ...


def check_params(plugin: SegmentModel, params: Mapping[str, float] | None) -> dict[str, float]:
    """Merge ``params`` over the plugin's defaults; unknown keys name the plugin."""
    merged = dict(plugin.defaults)
    for key, value in (params or {}).items():
        if key not in merged:
            raise PluginError(f"segment model {plugin.name!r}: unknown parameter {key!r}; "
                              f"known: {', '.join(sorted(merged)) or 'none'}")
        merged[key] = float(value)
    return merged


# ---------------------------------------------------------------- mesh helpers for plugins


def landmark_rows(indices: Sequence[int], n_landmarks: int) -> np.ndarray:
    """Mesh rows that are the landmarks themselves, (len(indices), p)."""
    rows = np.zeros((len(indices), n_landmarks))
    rows[np.arange(len(indices)), list(indices)] = 1.0
    return rows


def scaled_ring(indices: Sequence[int], factor: float, n_landmarks: int) -> np.ndarray:
    """Virtual mesh rows: the landmarks ``indices`` scaled by ``factor`` about their centroid.

    Linear in the landmarks (centroid + factor * (x - centroid)), so the ring follows
    the segment in every frame and every pose.
    """
    idx = list(indices)
    centroid = np.zeros(n_landmarks)
    centroid[idx] = 1.0 / len(idx)
    return factor * landmark_rows(idx, n_landmarks) + (1.0 - factor) * centroid[None, :]


def need_landmarks(plugin: str, n_landmarks: int, needed: int = 68) -> None:
    if n_landmarks < needed:
        raise PluginError(f"segment model {plugin!r}: needs the {needed} iBUG landmarks, "
                          f"the model has {n_landmarks}")


# ---------------------------------------------------------------- the built-ins


@dataclass(frozen=True)
class WholeFace:
    """The conventional model: one appearance model for the whole face, no segments."""

    name: str = "whole"
    defaults: Mapping[str, float] = field(default_factory=dict)

    def segments(self, n_landmarks: int, **params: float) -> list[SegmentSpec]:
        return []


def mouth_segment(n_landmarks: int, threshold: float, feather: float, variance: float,
                  max_modes: int, scale: float = 1.0, name: str = "mouth",
                  lips: bool = False, closed: bool = False, importance: float = 1.0,
                  owns: bool = False) -> SegmentSpec:
    """The inside of the mouth: inner-lip polygon; mesh over both lips and a ring just outside.

    The outer lip is only ~3.5 px above the inner one at the top centre (GRID), so
    a ring 1.25 times the outer lip about its centre gives the blend room. With
    ``lips``, the outline is the outer lip: the segment takes in the lips too.
    """
    mesh = np.concatenate([landmark_rows(INNER_LIP, n_landmarks),
                           landmark_rows(OUTER_LIP, n_landmarks),
                           scaled_ring(OUTER_LIP, 1.25, n_landmarks)])
    outline = range(len(INNER_LIP), len(INNER_LIP) + len(OUTER_LIP)) if lips else range(len(INNER_LIP))
    return SegmentSpec(name=name, mesh=mesh, outline=tuple(outline),
                       gap_pairs=((61, 67), (62, 66), (63, 65)), width_pair=(60, 64),
                       threshold=threshold, feather=feather, variance=variance,
                       max_modes=int(max_modes), scale=scale, closed=closed, importance=importance,
                       owns=owns)


def eye_segment(name: str, points: tuple[int, ...], n_landmarks: int, threshold: float,
                feather: float, variance: float, max_modes: int, scale: float = 1.0) -> SegmentSpec:
    """One eye: its six points, with a ring twice their size about their centre."""
    a, b, c, d, e, f = points          # corner, upper, upper, corner, lower, lower
    mesh = np.concatenate([landmark_rows(points, n_landmarks),
                           scaled_ring(points, 2.0, n_landmarks)])
    return SegmentSpec(name=name, mesh=mesh, outline=tuple(range(6)),
                       gap_pairs=((b, f), (c, e)), width_pair=(a, d),
                       threshold=threshold, feather=feather, variance=variance,
                       max_modes=int(max_modes), scale=scale)


@dataclass(frozen=True)
class MultiSegment:
    """The paper's MAM: the mouth and each eye.

    The mouth segment's outline is the outer lip by default (``lips`` 1): on
    validation clips (a 20-clip model, clips 21-26) the whole open mouth gained more
    than its inside alone (2 kbit/s, stand-in: mouth +1.17 against +1.00 dB, face
    +0.29 against +0.26; real codec: +0.84 against +0.74), the lips of an open mouth
    being as detailed as the teeth. ``lips`` 0 keeps the inner-lip polygon.

    Openness: the mouth is open when the mean inner-lip gap (61-67, 62-66, 63-65)
    is more than ``mouth_open`` of the inner mouth's width (60-64); on GRID s1 the
    ratio's median is 0.087 and 0.12 leaves about 40 % of frames open. An eye is
    open when its mean lid gap is more than ``eye_open`` of its width (36-39):
    the ratio's median is 0.30, and blinks fall below 0.15. ``lips`` 1 makes the
    mouth segment the whole mouth (outer-lip outline) rather than its inside.

    ``closed_mouth`` 1 adds a fourth segment, the lips of a *closed* mouth (the
    same outline, in use exactly when the mouth segment is not): closed lips and an
    open mouth are two clusters of appearance, each given its own PCA, so the
    mouth region has a sharp model in every frame; and since one of the two is in use
    in every frame, they own the mouth's pixels (``owns``): the whole-face appearance
    model holds them at the mean and c spends nothing there (``own_mouth`` 0: it models
    them as before). ``mouth_importance`` weights
    both mouth segments' pixel error in rate control (the mouth is what a
    lip-reader watches). Both chosen on validation clips (benchmarks/segments_notes.md).
    """

    name: str = "mam"
    defaults: Mapping[str, float] = field(default_factory=lambda: {
        "mouth_open": 0.12, "eye_open": 0.18, "feather": 3.0, "variance": 0.95,
        "mouth_modes": 30.0, "eye_modes": 12.0, "scale": 1.0, "lips": 1.0,
        "closed_mouth": 1.0, "mouth_importance": 2.0, "own_mouth": 1.0})

    def segments(self, n_landmarks: int, mouth_open: float = 0.12, eye_open: float = 0.18,
                 feather: float = 3.0, variance: float = 0.95, mouth_modes: float = 30.0,
                 eye_modes: float = 12.0, scale: float = 1.0, lips: float = 1.0,
                 closed_mouth: float = 1.0, mouth_importance: float = 2.0,
                 own_mouth: float = 1.0) -> list[SegmentSpec]:
        need_landmarks(self.name, n_landmarks)
        if not 0.0 < variance <= 1.0:
            raise PluginError(f"segment model 'mam': variance must be in (0, 1], got {variance}")
        if not 1.0 <= feather <= 10.0:
            raise PluginError(f"segment model 'mam': feather must be 1-10 pixels, got {feather}")
        if mouth_modes < 1 or eye_modes < 1:
            raise PluginError("segment model 'mam': mouth_modes and eye_modes must be at least 1")
        if not 0.1 <= mouth_importance <= 100.0:
            raise PluginError(f"segment model 'mam': mouth_importance must be 0.1-100, "
                              f"got {mouth_importance}")
        mouths = [mouth_segment(n_landmarks, mouth_open, feather, variance, int(mouth_modes), scale,
                                lips=bool(lips), importance=mouth_importance)]
        if closed_mouth and mouth_open >= 0:        # an always-open mouth is never closed
            # Together the two cover the mouth in every frame, so they can own its pixels.
            owns = bool(lips) and bool(own_mouth)
            mouths = [replace(mouths[0], owns=owns),
                      mouth_segment(n_landmarks, mouth_open, feather, variance, int(mouth_modes),
                                    scale, name="closed_mouth", lips=True, closed=True,
                                    importance=mouth_importance, owns=owns)]
        return [
            *mouths,
            eye_segment("right_eye", RIGHT_EYE, n_landmarks, eye_open, feather, variance,
                        int(eye_modes), scale),
            eye_segment("left_eye", LEFT_EYE, n_landmarks, eye_open, feather, variance,
                        int(eye_modes), scale),
        ]


segment_models: Registry[SegmentModel] = Registry(
    "segment model", SegmentModel, "facecast.segment_models")
segment_models.register(WholeFace())
segment_models.register(MultiSegment())
