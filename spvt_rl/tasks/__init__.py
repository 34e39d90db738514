"""Tasks: dynamics, initial states, safety, reward, expert and camera for each benchmark.

`make_task(cfg.task)` builds a task from its Hydra config: `name` selects the class below and
the optional `params` mapping is passed to its constructor.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from spvt_rl.config import to_container
from spvt_rl.tasks.base import Task

# name -> "module:Class"; modules are imported lazily so one task's deps never burden another.
TASKS: dict[str, str] = {
    "taxi": "spvt_rl.tasks.taxi:TaxiTask",
    "lane": "spvt_rl.tasks.lane:LaneTask",
    "minicity": "spvt_rl.tasks.minicity:MiniCityTask",
    "drone": "spvt_rl.tasks.drone:DroneTask",
    "carla_ref": "spvt_rl.tasks.carla_ref:CarlaReferenceTask",
}


def make_task(cfg: Mapping[str, Any] | Any) -> Task:
    """Instantiate the task named by `cfg["name"]` with `cfg.get("params", {})`."""
    cfg = to_container(cfg)
    name = cfg.get("name") if isinstance(cfg, Mapping) else None
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}")
    module_name, class_name = TASKS[name].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    params = cfg.get("params") or {}
    return cls(**params)


__all__ = ["TASKS", "Task", "make_task"]
