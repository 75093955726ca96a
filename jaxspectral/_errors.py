"""Exceptions and warnings raised by jaxspectral."""

from __future__ import annotations


class MeshError(ValueError):
    """A mesh cannot be used as given.

    The message names what is wrong and where (which face, vertex or edge), and what to do about it.
    """


class MeshWarning(UserWarning):
    """A mesh is usable but has a property the user should know about (e.g. unreferenced vertices)."""
