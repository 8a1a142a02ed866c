"""Built-in plugins and the registries that find third-party ones."""

from facecast.plugins.interpolation import Interpolator, interpolators
from facecast.plugins.reference import ReferenceShape, reference_shapes
from facecast.plugins.registry import Registry

__all__ = ["Interpolator", "Registry", "ReferenceShape", "interpolators", "reference_shapes"]
