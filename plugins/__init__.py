"""Built-in plugins and the registries that find third-party ones."""

from facecast.plugins.reference import ReferenceShape, reference_shapes
from facecast.plugins.registry import Registry

__all__ = ["Registry", "ReferenceShape", "reference_shapes"]
