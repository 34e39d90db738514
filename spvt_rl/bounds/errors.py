"""Errors raised by the bound engine (all are ValueErrors with a message naming the problem)."""

from __future__ import annotations


class BoundsError(ValueError):
    """Invalid input to `compute_bounds` (shapes, NaN, lower > upper, bad option)."""


class UnsupportedOperationError(BoundsError):
    """The traced module uses an operation the engine has no sound rule for."""
