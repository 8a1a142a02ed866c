"""The combined shape-and-appearance model of a talker: build, operate, store.

    from facecast.model import build_model, load_model, save_model, project, instance, render

``build`` (Procrustes, three PCAs, equation (1)) over ``procrustes``, ``pca``, ``warp``
and ``pointsets``; ``combined`` (the ``Model`` and its three operations, equation (2));
``segments`` (the MAM's segment sub-models); ``regions`` (face regions and PSNR);
``modelfile`` (the sealed container, spec/model.md), ``modelio`` (one ``load_model`` for
every model file) and ``compact`` (the codec model).
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".build": ["build_model"],
    ".combined": ["Model", "instance", "project", "render"],
    ".modelio": ["load_model", "model_info", "save_model"],
})
