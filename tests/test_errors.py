"""The error tree (facecast/errors.py) pinned, and every subsystem's own errors hung from it.

PyAV-style: each facecast error also inherits a builtin, so a caller can catch it as
``FacecastError`` or as that builtin. Adding, removing or re-parenting an error class
anywhere in the library fails here until the tables below are updated with it.
"""

from __future__ import annotations

import ast
import builtins
import importlib
import inspect
from pathlib import Path

import facecast
from facecast import errors
from facecast.errors import FacecastError

# facecast/errors.py: every class, its bases in order (the builtin one last).
TREE = {
    "FacecastError": (Exception,),
    "CorpusError": (FacecastError, ValueError),
    "ModelFileError": (FacecastError, ValueError),
    "ModelError": (FacecastError, ValueError),
    "PluginError": (FacecastError, LookupError),
    "BitstreamError": (FacecastError, ValueError),
}

# Exception classes the subsystems define themselves: module -> class -> bases, by name
# ("errors.X" is a class of the tree, a bare name a builtin, "module:X" another module's).
SUBSYSTEM_ERRORS = {
    "facecast.params": {"ParamFileError": ("errors.FacecastError", "ValueError")},
    "facecast.corpus.landmark_import": {"LandmarkImportError": ("errors.FacecastError", "ValueError")},
    "facecast.track.detect": {"DetectorError": ("errors.FacecastError", "RuntimeError")},
    "facecast.http": {"Refused": ("errors.FacecastError", "ValueError")},
    "facecast.model.engine": {"SchedulerError": ("errors.FacecastError", "ValueError")},
    "facecast.evaluation.batch": {"BatchError": ("errors.FacecastError", "ValueError")},
    "facecast.enrol.detect": {"LandmarksExtraMissing": ("errors.FacecastError", "ImportError")},
    "facecast.enrol.label": {"LabelError": ("errors.FacecastError", "ValueError")},
    "facecast.net.sockets": {"NetError": ("errors.FacecastError", "OSError")},
    "facecast.net.sources": {"SourceError": ("errors.FacecastError", "ValueError")},
    "facecast.net.models": {"ModelFetchError": ("facecast.net.sockets:NetError",)},
    "facecast.net.receiver": {"ForeignModelError": ("errors.FacecastError", "LookupError"),
                              "ModelPendingError": ("errors.FacecastError", "LookupError")},
    "facecast.net.wire": {"WireError": ("errors.FacecastError", "ValueError")},
    "facecast.net.audio": {"AudioSourceError": ("errors.FacecastError", "ValueError")},
    "facecast.model.plate": {"PlateFileError": ("errors.ModelFileError", "errors.ModelError")},
    "facecast.web.server": {"WebError": ("errors.FacecastError", "OSError")},
    "facecast.player.mp4": {"VideoWriteError": ("errors.FacecastError", "OSError")},
    "facecast.player.liveview": {"LiveViewError": ("errors.FacecastError", "OSError")},
    "facecast.speech.inventory": {"InventoryError": ("errors.FacecastError", "ValueError")},
    "facecast.speech.hmm": {"HMMFileError": ("errors.FacecastError", "ValueError")},
    "facecast.speech.synth": {"SynthesisError": ("errors.FacecastError", "ValueError")},
    "facecast.speech.lexicon": {"UnknownWordError": ("errors.FacecastError", "KeyError")},
    "facecast.speech.timing": {"TimingError": ("errors.FacecastError", "ValueError")},
    "facecast.perceptual.movies": {"PerceptualError": ("errors.FacecastError", "ValueError")},
    "facecast.perceptual.store": {"StoreError": ("facecast.perceptual.movies:PerceptualError",)},
    "facecast.cli.args": {"UsageError": ("errors.FacecastError", "ValueError")},
    "facecast.plugins.degradations": {"DegradationError": ("errors.FacecastError", "ValueError")},
    # A warning category, not an error: the one exception class outside the tree.
    "facecast.plugins.registry": {"PluginWarning": ("UserWarning",)},
}

# The subsystems: each top-level folder, installed as facecast.<folder>; facecast/ itself too.
SUBSYSTEMS = ("model", "codec", "corpus", "track", "enrol", "net", "web", "player", "speech", "perceptual",
              "evaluation", "cli", "plugins")

BUILTIN_EXCEPTIONS = {name for name, value in vars(builtins).items()
                      if isinstance(value, type) and issubclass(value, BaseException)}


def _resolve(name: str) -> type:
    if name.startswith("errors."):
        return getattr(errors, name.removeprefix("errors."))
    if ":" in name:
        module, cls = name.split(":")
        return getattr(importlib.import_module(module), cls)
    return getattr(builtins, name)


def _builtin_of(cls: type) -> type:
    """The most derived builtin exception ``cls`` inherits (Exception only for the base)."""
    return next(k for k in cls.__mro__[1:] if k.__module__ == "builtins")


def _exception_classes_in_source() -> dict[str, set[str]]:
    """Module -> names of the module-level classes whose source makes them exceptions.

    Read from the source, not from imports, so that a module nothing imports is seen too:
    a class is taken for an exception if its name ends in Error, Exception or Warning or
    one of its bases does, or a base is a builtin exception. Module-private classes
    (a leading underscore) are left out: control flow caught inside their own module
    (a refused request turned into an HTTP status), never raised to a caller."""
    found: dict[str, set[str]] = {}
    places = [("facecast", Path(facecast.__file__).parent)]
    places += [(f"facecast.{s}", Path(importlib.import_module(f"facecast.{s}").__path__[0]))
               for s in SUBSYSTEMS]
    for package, folder in places:
        for path in sorted(folder.glob("*.py")):
            module = package if path.stem == "__init__" else f"{package}.{path.stem}"
            if module == "facecast.errors":
                continue
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for node in ast.walk(tree):
                if not isinstance(node, ast.ClassDef):
                    continue
                bases = [ast.unparse(b).rsplit(".", 1)[-1] for b in node.bases]
                if node.name.startswith("_"):
                    continue
                if any(n.endswith(("Error", "Exception", "Warning")) or n in BUILTIN_EXCEPTIONS
                       for n in [node.name, *bases]):
                    assert node in tree.body, f"{path}: {node.name} is not at module level"
                    found.setdefault(module, set()).add(node.name)
    return found


def test_the_error_tree_is_pinned():
    defined = {name: cls for name, cls in vars(errors).items()
               if inspect.isclass(cls) and cls.__module__ == errors.__name__}
    assert set(defined) == set(TREE), "facecast/errors.py gained or lost a class: update TREE"
    for name, bases in TREE.items():
        cls = defined[name]
        assert cls.__bases__ == bases, (name, cls.__bases__)
        assert issubclass(cls, FacecastError) and issubclass(cls, bases[-1])
        if cls is not FacecastError:
            # PyAV-style: catchable as the tree's base and as its builtin
            assert _builtin_of(cls) is bases[-1] and bases[-1] is not Exception, name
            exc = cls("x")
            for catch in (FacecastError, bases[-1]):
                try:
                    raise exc
                except catch as caught:
                    assert caught is exc
    assert FacecastError.__bases__ == (Exception,) and _builtin_of(FacecastError) is Exception


def test_every_subsystem_error_is_pinned_and_hangs_from_the_tree():
    in_source = _exception_classes_in_source()
    pinned = {module: set(classes) for module, classes in SUBSYSTEM_ERRORS.items()}
    assert in_source == pinned, "an exception class was added or removed: update SUBSYSTEM_ERRORS"
    for module, classes in SUBSYSTEM_ERRORS.items():
        loaded = importlib.import_module(module)
        for name, bases in classes.items():
            cls = getattr(loaded, name)
            where = f"{module}.{name}"
            assert cls.__module__ == module, where
            assert cls.__bases__ == tuple(_resolve(b) for b in bases), (where, cls.__bases__)
            if issubclass(cls, Warning):
                assert not issubclass(cls, FacecastError), where
                continue
            assert issubclass(cls, FacecastError), where
            # and a builtin besides, as the tree's own classes do
            builtin = _builtin_of(cls)
            assert builtin is not Exception and issubclass(cls, builtin), where
