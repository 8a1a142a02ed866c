"""Measuring facecast on a corpus: reconstruction, the codec, segment models, the paper's figures.

``reconstruct`` (``eval reconstruct``), ``codec`` (``eval codec``), ``segments``
(``eval segments``), ``figure1`` and ``figure4``. Nothing below this layer imports it.
"""
