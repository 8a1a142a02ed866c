"""Tracking a face through video with a facecast model (design paper section 4).

* ``aam``: project-out inverse compositional AAM fitting of one image.
* ``appearance``: the gray appearance it fits (from the model, or from its training frames
  with a ring beyond the face outline), stored beside the model as ``MODEL.aam.npz``.
* ``detect``: the Haar-cascade start.
* ``tracker``: frame by frame, with loss detection and recovery, per-frame quality.
* ``video``, ``evaluate``, ``bootstrap``: ``facecast track``, ``eval track``, ``bootstrap``.
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".aam": ["FittingModel"],
    ".appearance": ["fitting_appearance"],
    ".tracker": ["TrackedFrame", "Tracker"],
})
