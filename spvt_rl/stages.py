"""Cached pipeline stages.

Each stage (dataset, generator, anchor controller, ...) stores its artifact under
`<home>/<task>/<stage>-<hash>`, where the hash covers the stage's own config and the keys of the
stages it was built from. A second run with the same settings reuses the artifact and says so.
Artifacts are built in a temporary sibling folder and renamed into place when complete, so a
killed build never leaves a half-written artifact that looks finished.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spvt_rl.config import to_container

log = logging.getLogger(__name__)

_DONE = "COMPLETE"


def cache_home(home: str | os.PathLike) -> Path:
    """Expand `~` and environment variables in the configured cache root."""
    return Path(os.path.expandvars(os.path.expanduser(str(home)))).resolve()


#: task keys that set how other sections run, not what the task is: they key no stage through
#: the task (each stage sees its own resolved setting): the bound cap (`loss.bound_options`), the
#: preset sizes (`quick`), the anchor and cGAN recipes (`anchor`, `gan`, read by `pretrain` and
#: `gan` through the additive generator's config) and the comparison's table horizons
#: (`compare_table_ks`)
NOT_TASK_KEYS = ("crown_max_neurons", "quick", "anchor", "gan", "compare_table_ks")


def task_key(task_cfg: Any) -> dict[str, Any]:
    """The task config as a stage-key part: without `NOT_TASK_KEYS`."""
    values = to_container(task_cfg) or {}
    return {k: v for k, v in values.items() if k not in NOT_TASK_KEYS}


def stage_key(*parts: Any) -> str:
    """Stable short hash of JSON-serialisable config parts (OmegaConf nodes are resolved)."""
    payload = json.dumps([to_container(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Stage:
    """One cached artifact: `<home>/<task>/<name>-<key>`."""

    home: Path
    task: str
    name: str
    key: str

    @property
    def path(self) -> Path:
        return self.home / self.task / f"{self.name}-{self.key}"

    def is_complete(self) -> bool:
        return (self.path / _DONE).is_file()

    def build(self, builder: Callable[[Path], None], *, force: bool = False) -> Path:
        """Return the artifact folder, running `builder(tmp_dir)` first when it is missing."""
        if self.is_complete() and not force:
            log.info(f"{self.name}: reusing cached artifact {self.path}")
            return self.path
        log.info(f"{self.name}: building artifact {self.path}")
        tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        try:
            builder(tmp)
            (tmp / _DONE).write_text("ok\n")
            if self.path.exists():
                shutil.rmtree(self.path)
            os.replace(tmp, self.path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return self.path


def make_stage(home: str | os.PathLike, task: str, name: str, *key_parts: Any) -> Stage:
    """A `Stage` whose key hashes `key_parts` (its own config plus upstream stage keys)."""
    return Stage(cache_home(home), task, name, stage_key(name, *key_parts))
