"""A region model's synthesis drawn over a whole-face one, so the jaw moves with the mouth.

``facecast say MODEL INV "text" --face FACE_MODEL FACE_INV``: the units are chosen in the
region (speech) model's inventory, as always; the whole-face inventory must hold the same
units (built from the same clips and TextGrids), and the same units, timings and windows
give the face's c. Each frame, the whole face is rendered into the background, then the
region model's face is drawn at the pose its points have in that rendered face (the
similarity fit of those landmarks), so the mouth sits where the face's jaw put it.
"""

from __future__ import annotations

import numpy as np

from facecast.model.combined import Model, shape_params
from facecast.speech.inventory import Inventory, InventoryError
from facecast.speech.synth import UnitIndex, concatenate
from facecast.speech.textgrid import Interval


def check_same_units(region: Inventory, face: Inventory, where: str) -> None:
    """InventoryError unless the two inventories hold the same units of the same clips."""
    same = (np.array_equal(region.clips, face.clips) and np.array_equal(region.phone, face.phone)
            and np.array_equal(region.clip, face.clip)
            and np.allclose(region.start, face.start) and np.allclose(region.end, face.end))
    if not same:
        raise InventoryError(f"{where}: not the same units as the speech inventory (build both "
                             f"with facecast inventory from the same clips and --align folder)")


def face_trajectory(face_index: UnitIndex, units: list[int], targets: list[Interval],
                    n_frames: int) -> np.ndarray:
    """The whole face's c for units chosen in the region inventory, at the background's level."""
    return concatenate(face_index, units, targets, n_frames, 1.0, face_index.background_level())


def render_composite(face_model: Model, face_pose: np.ndarray, face_c: np.ndarray,
                     region_model: Model, region_c: np.ndarray, background: np.ndarray) -> np.ndarray:
    """The face of (face_pose, face_c) in ``background``, the region model's face over it."""
    frame = face_model.renderer.render(face_pose, face_c, background)
    landmarks = face_model.renderer.landmarks(face_pose, face_c)
    region_pose, _b_s = shape_params(region_model, landmarks)
    return region_model.renderer.render(region_pose, region_c, frame)
