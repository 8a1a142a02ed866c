"""A third-party segment model for facecast: the teeth, only when the mouth is wide open.

facecast's built-in "mam" gives the whole inside of the mouth a model of its own
whenever the lips part a little. Teeth show only when the mouth opens wide, and
they are the sharpest thing in it; this plugin declares one segment for them:
the inner-lip polygon, open when the mean lip gap is more than ``open`` of the
mouth's width, coded as the paper codes a segment (its own appearance replaces
the whole-face model's there: ``predict=False``), with a narrow blend.

Install it (``pip install ./examples/facecast-teeth-segment``) and it is found by
its entry point in the group ``facecast.segment_models``; nothing in facecast
changes::

    facecast build CORPUS -o teeth.fcm --segments teeth --segment-param open=0.25
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facecast.plugins.segments import SegmentSpec, landmark_rows, scaled_ring

INNER_LIP = tuple(range(60, 68))
OUTER_LIP = tuple(range(48, 60))


@dataclass(frozen=True)
class TeethSegment:
    """The ``SegmentModel`` protocol: ``name``, ``defaults`` and ``segments``."""

    name: str = "teeth"
    defaults: dict = field(default_factory=lambda: {"open": 0.2, "modes": 8.0, "feather": 2.0})

    def segments(self, n_landmarks: int, open: float = 0.2, modes: float = 8.0,
                 feather: float = 2.0) -> list[SegmentSpec]:
        if n_landmarks != 68:
            raise ValueError(f"teeth: needs the 68 iBUG landmarks, got {n_landmarks}")
        # The mesh: inner lip (the outline), outer lip, and a ring a little outside it,
        # each row a fixed combination of landmarks summing to one.
        mesh = np.concatenate([landmark_rows(INNER_LIP, n_landmarks),
                               landmark_rows(OUTER_LIP, n_landmarks),
                               scaled_ring(OUTER_LIP, 1.2, n_landmarks)])
        return [SegmentSpec(name="teeth", mesh=mesh, outline=tuple(range(8)),
                            gap_pairs=((61, 67), (62, 66), (63, 65)), width_pair=(60, 64),
                            threshold=float(open), feather=float(feather), variance=0.95,
                            max_modes=int(modes), predict=False)]
