"""Built-in plugins and the registries that find third-party ones."""

from facecast.lazy import lazy_exports

# The outputs' registry is facecast.player.sinks.outputs, beside the built-in outputs
# (PyAV, the HTTP server); plugins/outputs.py holds the protocol a plugin is written to.
__all__, __getattr__ = lazy_exports(__name__, {
    ".interpolation": ["Interpolator", "interpolators"],
    ".outputs": ["Output", "OutputFrame", "Sink"],
    ".reference": ["ReferenceShape", "reference_shapes"],
    ".registry": ["PluginFailure", "PluginWarning", "Registry"],
})
