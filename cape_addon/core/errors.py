"""The add-on's own exception types: what a user (or a pipeline) did that the add-on cannot
use, each with a message that says why and what to do. Anything else raised inside the add-on
is a bug, reported as an internal error with its traceback in a file
(:mod:`cape_addon.blender.io.report`)."""
from __future__ import annotations


class CapeError(ValueError):
    """Base of every user error: the message is for the user (no traceback is needed)."""


class InputError(CapeError):
    """An input array the core was given is unusable (wrong shape, NaN, out of range): a pose
    sequence, skin weights, a style code, offsets to encode."""
