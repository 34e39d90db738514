"""The layers never import an entry point, and no entry point imports another (DESIGN.md: data
flows one way; entry points are thin: parse config, build objects, call a layer).

Reads every module under `spvt_rl/` with `ast` (nothing is imported): top-level and
function-local `import` / `from ... import`, and string literals naming an entry-point module
(`importlib.import_module("spvt_rl.train")` or a module name handed to a helper that imports it).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "spvt_rl"

#: the `python -m spvt_rl.<verb>` modules (verify's is its package's __main__ and command)
ENTRY_POINTS = frozenset(
    f"spvt_rl.{name}"
    for name in (
        "train", "pretrain", "fit_generator", "invert", "evaluate", "pipeline", "collect", "compare",
        "verify.command", "verify.__main__",
    )
)  # fmt: skip


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def resolve(module: str, node: ast.ImportFrom) -> str:
    """Absolute module of a `from ... import` (relative imports resolved against `module`)."""
    if not node.level:
        return node.module or ""
    package = module.split(".")
    is_package = (PACKAGE.parent / Path(*package) / "__init__.py").is_file()
    base = package if is_package else package[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def imported_modules(source: str, module: str) -> Iterator[tuple[str, int]]:
    """(module named, line) for every import statement or module-name string in `source`."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            origin = resolve(module, node)
            yield origin, node.lineno
            for alias in node.names:  # `from spvt_rl import train` imports a module too
                yield f"{origin}.{alias.name}", node.lineno
        elif isinstance(node, ast.Constant) and str(node.value).startswith("spvt_rl."):
            yield node.value, node.lineno  # importlib.import_module("spvt_rl.x"), or a helper's


def modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_the_walk_sees_every_kind_of_import():
    """The checker itself: function-local, relative, `from` of a module, importlib strings."""
    names = {module_name(p) for p in modules()}
    assert names >= ENTRY_POINTS, sorted(ENTRY_POINTS - names)
    source = (
        "import importlib\n"
        "def f():\n    from spvt_rl import pretrain\n"
        "def g():\n    from ..train import run\n"
        "def h():\n    return importlib.import_module('spvt_rl.evaluate')\n"
        "def i():\n    from . import command\n"
    )
    found = {name for name, _ in imported_modules(source, "spvt_rl.verify.stats")}
    assert found >= {"spvt_rl.pretrain", "spvt_rl.train", "spvt_rl.evaluate"}
    assert "spvt_rl.verify.command" in found
    main = PACKAGE / "verify" / "__main__.py"
    assert "spvt_rl.verify.command" in {
        n for n, _ in imported_modules(main.read_text(), "spvt_rl.verify.__main__")
    }


#: the one entry point allowed to import another: `python -m spvt_rl.verify` is its command
SAME_COMMAND = {"spvt_rl.verify.__main__": {"spvt_rl.verify.command"}}

#: an entry point longer than this is doing a layer's work
MAX_ENTRY_POINT_LINES = 200


def entry_point_paths() -> list[Path]:
    return [p for p in modules() if module_name(p) in ENTRY_POINTS]


@pytest.mark.parametrize("path", modules(), ids=module_name)
def test_layers_do_not_import_entry_points(path):
    module = module_name(path)
    if module in ENTRY_POINTS:
        pytest.skip("entry points: test_entry_points_do_not_import_entry_points")
    bad = [
        f"line {line}: {name}"
        for name, line in imported_modules(path.read_text(), module)
        if name in ENTRY_POINTS
    ]
    assert not bad, f"{module} (a layer) imports entry points: {bad}"


@pytest.mark.parametrize("path", entry_point_paths(), ids=module_name)
def test_entry_points_do_not_import_entry_points(path):
    """What two commands share (the pipeline runs every stage) lives in a layer both import."""
    module = module_name(path)
    allowed = SAME_COMMAND.get(module, set())
    bad = [
        f"line {line}: {name}"
        for name, line in imported_modules(path.read_text(), module)
        if name in ENTRY_POINTS and name != module and name not in allowed
    ]
    assert not bad, f"{module} (an entry point) imports other entry points: {bad}"


def test_the_entry_point_check_sees_an_entry_point_importing_another():
    source = "from spvt_rl import train\nfrom spvt_rl.verify.command import run\n"
    found = {name for name, _ in imported_modules(source, "spvt_rl.pipeline")}
    assert {"spvt_rl.train", "spvt_rl.verify.command"} <= found & ENTRY_POINTS


@pytest.mark.parametrize("path", entry_point_paths(), ids=module_name)
def test_entry_points_are_thin(path):
    n = len(path.read_text().splitlines())
    assert n < MAX_ENTRY_POINT_LINES, f"{module_name(path)} has {n} lines; move work to a layer"


@pytest.mark.parametrize("path", modules(), ids=module_name)
def test_project_imports_sit_at_the_top(path):
    """A function-local `spvt_rl` import hides an edge between layers (optional third-party
    packages may still be imported lazily)."""
    hidden = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            hidden += [
                f"line {node.lineno} in {fn.name}(): {ast.unparse(node)}"
                for node in ast.walk(fn)
                if isinstance(node, ast.Import | ast.ImportFrom)
                and any(
                    name.startswith("spvt_rl")
                    for name, _ in imported_modules(ast.unparse(node), module_name(path))
                )
            ]
    assert not hidden, f"{module_name(path)}: move these imports to the top: {hidden}"


#: the packages below `artifacts/` take typed settings objects, never a config: the config
#: becomes objects in `artifacts/` (stages, `build_trainer`), `workflows/` and the entry points
CONFIG_FREE = ("dynamics", "bounds", "models", "tasks", "data", "verify", "objectives",
               "trainers", "reports")  # fmt: skip
CONFIG_PACKAGES = ("omegaconf", "hydra")


def config_free_paths() -> list[Path]:
    """Every module of a CONFIG_FREE package (`spvt_rl.<package>.*`), entry points aside."""
    parts = {p: p.relative_to(PACKAGE).parts for p in modules()}
    return [
        p
        for p, part in parts.items()
        if len(part) > 1 and part[0] in CONFIG_FREE and module_name(p) not in ENTRY_POINTS
    ]


@pytest.mark.parametrize("path", config_free_paths(), ids=module_name)
def test_lower_layers_take_no_config(path):
    module = module_name(path)
    bad = [
        f"line {line}: {name}"
        for name, line in imported_modules(path.read_text(), module)
        if name.split(".")[0] in CONFIG_PACKAGES
    ]
    assert not bad, f"{module} reads a config ({bad}); take a typed settings object instead"


def test_the_config_check_sees_omegaconf_and_hydra_imports():
    source = "from omegaconf import DictConfig\nimport hydra\n"
    found = {name.split(".")[0] for name, _ in imported_modules(source, "spvt_rl.trainers.x")}
    assert set(CONFIG_PACKAGES) <= found
    assert any(module_name(p) == "spvt_rl.trainers.supervised" for p in config_free_paths())
