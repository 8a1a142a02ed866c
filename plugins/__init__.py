"""Built-in plugins and the registries that find third-party ones."""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".interpolation": ["Interpolator", "interpolators"],
    ".reference": ["ReferenceShape", "reference_shapes"],
    ".registry": ["Registry"],
})
