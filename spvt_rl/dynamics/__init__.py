"""Known system models f: a concrete step and a sound interval step."""

from spvt_rl.dynamics.base import Dynamics

__all__ = ["Dynamics"]
