"""Errors raised for bad user input.

Every check that rejects a scene file, a property or a variant raises :class:`LightsliceError`
early, with a one-line message naming the file, parameter and value, so that users never see a
traceback from deep inside Dr.Jit. The CLI prints the message and exits with status 2.
"""

from __future__ import annotations


class LightsliceError(ValueError):
    """A clear, user-facing error: bad scene file, property value, variant or emitter type."""
