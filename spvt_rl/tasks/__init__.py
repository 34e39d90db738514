"""Tasks: dynamics, initial states, safety, reward, expert and camera for each benchmark."""

from spvt_rl.tasks.base import Task

__all__ = ["Task"]
