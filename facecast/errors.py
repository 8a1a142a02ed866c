"""The error tree. Each class also inherits a builtin so callers can catch either."""


class FacecastError(Exception):
    """Base of every error facecast raises on purpose."""


class CorpusError(FacecastError, ValueError):
    """A corpus folder, or one of its files, cannot be used. The message names the file."""


class ModelFileError(FacecastError, ValueError):
    """A model file is corrupt, truncated, foreign or of an unknown version."""


class ModelError(FacecastError, ValueError):
    """A model cannot be built or used with the arguments given."""


class PluginError(FacecastError, LookupError):
    """A plugin is unknown, malformed, or registered twice."""


class BitstreamError(FacecastError, ValueError):
    """A stream header, packet or stream file is malformed, truncated or for another model.

    The message names the field at fault (spec/bitstream.md)."""
