"""The package's exceptions (defined in :mod:`bemtrack_cli.core.errors`, so the pure core raises
them without importing upward). The CLI turns each into one ``Error:`` line and exit code 1."""

from .core.errors import (
    ArtifactError,
    BadFrameError,
    BemtrackError,
    ConfigError,
    GeometryError,
    InputError,
    OutputError,
)

__all__ = ["ArtifactError", "BadFrameError", "BemtrackError", "ConfigError", "GeometryError",
           "InputError", "OutputError"]
