"""Exceptions raised by vservo. Every error of the Rust core arrives as one of these, with the
Rust message; no panic crosses the boundary (it becomes a :class:`VservoError`)."""


class VservoError(Exception):
    """Base class of every vservo error."""


class InvalidInputError(VservoError, ValueError):
    """A bad argument: wrong shape, dtype, value or parameter name."""


class FileFormatError(VservoError, ValueError):
    """A file that exists but is not what it should be (truncated, corrupt, other format)."""


class VservoFileNotFoundError(VservoError, FileNotFoundError):
    """A file that does not exist."""


class VservoIOError(VservoError, OSError):
    """Another input/output failure (permissions, full disk, ...)."""


__all__ = [
    "VservoError",
    "InvalidInputError",
    "FileFormatError",
    "VservoFileNotFoundError",
    "VservoIOError",
]
