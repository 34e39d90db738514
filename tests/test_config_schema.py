"""The structured schema (`spvt_rl/schema.py`): unknown keys and wrong types fail at compose
time with the key's name, and every key in `conf/` is read by some code."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import spvt_rl
from spvt_rl.config import compose, config_dir
from spvt_rl.schema import validate

PACKAGE = Path(spvt_rl.__file__).resolve().parent


def test_unknown_override_names_the_key() -> None:
    with pytest.raises(ConfigCompositionException, match="lambda_perff"):
        compose(["loss.lambda_perff=1"])


def test_added_key_names_the_key() -> None:
    with pytest.raises(ValueError, match=r"loss\.foo"):
        compose(["+loss.foo=1"])


def test_wrong_type_names_the_key() -> None:
    with pytest.raises(ConfigCompositionException, match=r"train\.epochs"):
        compose(["train.epochs=abc"])


def test_yaml_key_that_no_schema_declares_fails(tmp_path: Path) -> None:
    conf = tmp_path / "conf"
    shutil.copytree(config_dir(), conf)
    text = (conf / "config.yaml").read_text()
    (conf / "config.yaml").write_text(text.replace("loss:\n", "loss:\n  lamda_safety: 2.0\n", 1))
    with (
        initialize_config_dir(config_dir=str(conf), version_base="1.3"),
        pytest.raises(ConfigCompositionException) as err,
    ):
        hydra_compose(config_name="config")
    assert "lamda_safety" in repr(err.value) + repr(err.value.__cause__)


def test_values_are_typed() -> None:
    cfg = compose(["loss.lambda_safety=2", "verify.n=30"])
    assert isinstance(cfg.loss.lambda_safety, float) and cfg.loss.lambda_safety == 2.0
    assert isinstance(cfg.verify.n, int)
    validate(cfg)  # a composed config passes the entry point's check


def _leaf_keys(node, prefix: str = ""):
    if OmegaConf.is_dict(node):
        for key in node:
            if key in ("defaults", "hydra"):
                continue
            yield from _leaf_keys(node._get_node(key), f"{prefix}{key}.")
    elif not OmegaConf.is_list(node):
        yield prefix.rstrip(".")


def _reader_text() -> str:
    """The package's code (the schema aside) and the interpolations of conf/ (`${...}`, which
    read keys such as `task.quick.verify_n` for a preset)."""
    files = [p for p in PACKAGE.rglob("*.py") if p.name != "schema.py"]
    interpolations = [
        m for p in config_dir().rglob("*.yaml") for m in re.findall(r"\$\{[^}]*\}", p.read_text())
    ]
    return "\n".join([*(p.read_text() for p in files), *interpolations])


def test_every_conf_key_is_read_by_code() -> None:
    """A key of any conf/ file whose name appears nowhere in the package nor in an
    interpolation is dead config."""
    code = _reader_text()
    dead = []
    for path in sorted(config_dir().rglob("*.yaml")):
        node = OmegaConf.load(path)
        for key in _leaf_keys(node):
            if key == "preset_name" or key.startswith("params."):
                continue  # preset_name: run reports; params: the task class's keyword arguments
            name = key.split(".")[-1]
            if not re.search(rf"\b{re.escape(name)}\b", code):
                dead.append(f"{path.relative_to(config_dir())}: {key}")
    assert not dead, f"conf keys no code reads: {dead}"


@pytest.mark.parametrize("task", ["lane", "taxi", "minicity", "drone", "carla_ref"])
def test_task_params_are_the_task_class_arguments(task: str) -> None:
    """`make_task` passes `params` as keyword arguments: an unknown one is an error there."""
    from spvt_rl.tasks import make_task

    cfg = compose([f"task={task}"])
    params = OmegaConf.to_container(cfg.task.params, resolve=True)
    bad = OmegaConf.to_container(cfg.task, resolve=True)
    bad["params"] = {**params, "no_such_param": 1}
    with pytest.raises(TypeError, match="no_such_param"):
        make_task(bad)


@pytest.mark.parametrize("task", ["lane", "taxi", "minicity", "drone", "carla_ref"])
@pytest.mark.parametrize("preset", ["smoke", "quick", "paper"])
def test_yaml_sets_every_schema_key(task: str, preset: str) -> None:
    """The schema has no defaults of its own: every key gets its value from conf/."""
    cfg = compose([f"task={task}", f"preset={preset}"])
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)


def test_group_override_typo_names_the_key() -> None:
    with pytest.raises(ConfigCompositionException, match="hiden"):
        compose(["generator.hiden=[8]"])
