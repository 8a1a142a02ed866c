"""Tracking a face through video with a facecast model (issue 3; design paper section 4).

* ``aam``: project-out inverse compositional AAM fitting of one image.
* ``appearance``: the gray appearance it fits (from the model, or from its training frames
  with a ring beyond the face outline), stored beside the model as ``MODEL.aam.npz``.
* ``detect``: the Haar-cascade start.
* ``tracker``: frame by frame, with loss detection and recovery, per-frame quality.
* ``video``, ``evaluate``, ``bootstrap``: ``facecast track``, ``eval track``, ``bootstrap``.
"""

from facecast.track.aam import FittingModel
from facecast.track.appearance import fitting_appearance
from facecast.track.tracker import TrackedFrame, Tracker

__all__ = ["FittingModel", "TrackedFrame", "Tracker", "fitting_appearance"]
