"""Typed errors the library raises outside jit (inside jit it returns flags instead)."""


class BiglideError(ValueError):
    """Base class of every error the library raises on bad input."""


class ParameterError(BiglideError):
    """A parameter is missing, unknown, non-finite or breaks a physical rule."""


class WorkspaceError(BiglideError):
    """A pose is at or beyond a singularity, or outside the workspace or the stroke."""


class GainError(BiglideError):
    """A gain is unknown, negative, non-finite or breaks the pole constraint."""


class ConfigError(BiglideError):
    """An unknown name (controller, trajectory, option) or a malformed setting."""


class OutputError(BiglideError):
    """An output file or directory cannot be written (not writable, disk full)."""


class ClusterError(BiglideError):
    """A Dask cluster cannot be reached, or lost a chunk more often than it allows."""
