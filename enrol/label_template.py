"""The iBUG 68-point template: the points a frame starts from before any model, and
the groups the labelling page joins with lines.

``TEMPLATE`` is a mean face in iBUG 68-point order (jaw 0-16, brows 17-26, nose 27-35,
eyes 36-47, lips 48-67), centred on the origin, unit Frobenius norm, ``y`` down, the
eye corners 36 and 45 level. It is the generalised Procrustes mean of every fifth
frame of GRID s1 (2,994 frames of dlib's 68-point landmarks), made left-right
symmetric by averaging it with its mirror image (``MIRROR``) so that it carries no
one talker's asymmetry; rounded to 4 decimals. It is placed into a face detector's
box by the relation the tracker's start uses (``track.detect``: ``BOX_OFFSET``,
``BOX_SCALE``, measured for the unit-norm mean shape), so a detected face gets the
same start the tracker gives it.
"""

from __future__ import annotations

import numpy as np

from facecast.track.detect import BOX_OFFSET, BOX_SCALE

__all__ = ["GROUPS", "MIRROR", "TEMPLATE", "default_box", "template_in_box"]

TEMPLATE = np.array([
    (-0.1468, -0.0766), (-0.1435, -0.0352), (-0.1403, 0.0057), (-0.1366, 0.0471),
    (-0.1266, 0.0860), (-0.1057, 0.1198), (-0.0755, 0.1467), (-0.0408, 0.1666),
    (-0.0000, 0.1736), (0.0408, 0.1666), (0.0755, 0.1467), (0.1057, 0.1198),
    (0.1266, 0.0860), (0.1366, 0.0471), (0.1403, 0.0057), (0.1435, -0.0352),
    (0.1468, -0.0766), (-0.1219, -0.1164), (-0.1068, -0.1388), (-0.0805, -0.1467),
    (-0.0524, -0.1442), (-0.0251, -0.1361), (0.0251, -0.1361), (0.0524, -0.1442),
    (0.0805, -0.1467), (0.1068, -0.1388), (0.1219, -0.1164), (-0.0000, -0.1018),
    (-0.0000, -0.0741), (-0.0000, -0.0472), (-0.0000, -0.0188), (-0.0318, 0.0107),
    (-0.0160, 0.0140), (-0.0000, 0.0170), (0.0160, 0.0140), (0.0318, 0.0107),
    (-0.0918, -0.0917), (-0.0757, -0.0998), (-0.0561, -0.0993), (-0.0379, -0.0882),
    (-0.0566, -0.0842), (-0.0766, -0.0840), (0.0379, -0.0882), (0.0561, -0.0993),
    (0.0757, -0.0998), (0.0918, -0.0917), (0.0766, -0.0840), (0.0566, -0.0842),
    (-0.0577, 0.0743), (-0.0379, 0.0640), (-0.0163, 0.0571), (-0.0000, 0.0618),
    (0.0163, 0.0571), (0.0379, 0.0640), (0.0577, 0.0743), (0.0385, 0.0914),
    (0.0175, 0.0996), (-0.0000, 0.1014), (-0.0175, 0.0996), (-0.0385, 0.0914),
    (-0.0480, 0.0748), (-0.0164, 0.0701), (-0.0000, 0.0718), (0.0164, 0.0701),
    (0.0480, 0.0748), (0.0165, 0.0804), (-0.0000, 0.0823), (-0.0165, 0.0804),
])

# Point i of a face seen in a mirror is point MIRROR[i] (iBUG's left-right pairs).
MIRROR = np.array(list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30]
                  + [35, 34, 33, 32, 31] + [45, 44, 43, 42, 47, 46] + [39, 38, 37, 36, 41, 40]
                  + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
                  + [64, 63, 62, 61, 60, 67, 66, 65])

# The iBUG groups: (name, kind, first, last, closed), points first..last joined in order
# (the talker's right is the picture's left). The page colours them by kind.
GROUPS = (("jaw", "jaw", 0, 16, False), ("right brow", "brow", 17, 21, False),
          ("left brow", "brow", 22, 26, False), ("nose bridge", "nose", 27, 30, False),
          ("nostrils", "nose", 31, 35, False), ("right eye", "eye", 36, 41, True),
          ("left eye", "eye", 42, 47, True), ("outer lips", "lips", 48, 59, True),
          ("inner lips", "lips", 60, 67, True))


def template_in_box(box) -> np.ndarray:
    """The template (68, 2) placed in a detector box ``(x, y, w, h)`` of image pixels."""
    x, y, w, h = (float(v) for v in box)
    centre = np.array([x + w / 2 + BOX_OFFSET[0] * w, y + h / 2 + BOX_OFFSET[1] * w])
    return TEMPLATE * BOX_SCALE * w + centre


def default_box(width: int, height: int) -> tuple[float, float, float, float]:
    """Where a face is guessed to be when the detector finds none: a centred square of
    0.4 of the shorter side (a head-and-shoulders shot, as GRID's)."""
    side = 0.4 * min(width, height)
    return ((width - side) / 2, (height - side) / 2 - 0.1 * side, side, side)
