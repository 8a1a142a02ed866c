"""Enrolment: from a talker's recording (video only) to a corpus and a model.

* ``detect``: automatic 68-point landmarks (dlib's shape predictor, the optional
  ``facecast[landmarks]`` extra), written as a corpus (``facecast landmarks``).
* ``label``: the labelling page (``facecast label``): a few frames placed by hand,
  the rest predicted by a model of the frames done so far.
* ``pipeline``: ``facecast enrol``, landmarks or labels → bootstrap tracking → the
  full model, the MAM and the codec model, with a held-out report.
"""
