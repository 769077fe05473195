"""The tree's layers: schemas -> the library (`hil`) -> the components (`services`) -> the commands
(`hil.commands`). Each module imports only from its own layer or those before it, and a component's
modules import no other component. Every import is read from the sources, those inside functions too."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "hil", "services")
LAYERS = ("schemas", "library", "components", "commands")


def layer_of(module: str) -> str | None:
    """The layer of a project module; None for one from outside the project."""
    top = module.split(".")[0]
    if top == "schemas":
        return "schemas"
    if module in ("hil.__main__", "hil.commands") or module.startswith("hil.commands."):
        return "commands"  # `python -m hil` is the command line too
    if top == "hil":
        return "library"
    if top == "services":
        return "components"
    return None


def component_of(module: str) -> str | None:
    """The component a module belongs to (`services.NAME...`); None for one that is not a component's."""
    parts = module.split(".")
    if parts[0] != "services" or len(parts) < 2 or not (ROOT / "services" / parts[1]).is_dir():
        return None
    return parts[1]


def modules() -> Iterator[tuple[str, Path]]:
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def imports(module: str, path: Path) -> Iterator[tuple[int, str]]:
    """(line, module imported) for every import in `path`, relative ones resolved."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            yield node.lineno, base
            # `from hil import rmw` imports the module hil.rmw
            yield from ((node.lineno, f"{base}.{alias.name}") for alias in node.names if _is_module(base, alias.name))


def _is_module(package: str, name: str) -> bool:
    folder = ROOT.joinpath(*package.split("."))
    return (folder / f"{name}.py").is_file() or (folder / name / "__init__.py").is_file()


def crossings(module: str, path: Path) -> list[str]:
    """Each import of `path` (the source of `module`) that crosses a layer upwards or into another component."""
    own_layer, own_component = layer_of(module), component_of(module)
    assert own_layer is not None
    found = []
    for line, imported in imports(module, path):
        layer = layer_of(imported)
        if layer is None:
            continue
        where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}: {module} imports {imported}"
        if LAYERS.index(layer) > LAYERS.index(own_layer):
            found.append(f"{where}: the {own_layer} layer imports the {layer} layer")
        other = component_of(imported)
        if own_component is not None and other is not None and other != own_component:
            found.append(f"{where}: component {own_component} imports component {other}")
    return found


def test_every_module_imports_only_its_layer_and_those_before() -> None:
    assert [c for module, path in modules() for c in crossings(module, path)] == []


@pytest.mark.parametrize(
    ("module", "source", "why"),
    [
        ("hil.bus", "from hil.commands.up import run\n", "the library layer imports the commands layer"),
        (
            "hil.keys",
            "def f():\n    from services.recorder.sink import KeyStats\n",
            "the library layer imports the components layer",
        ),
        ("services.view.service", "from services.recorder import sink\n", "component view imports component recorder"),
        ("schemas", "import hil.codec\n", "the schemas layer imports the library layer"),
    ],
)
def test_the_check_sees_a_crossing(tmp_path: Path, module: str, source: str, why: str) -> None:
    path = tmp_path / "m.py"
    path.write_text(source)
    found = crossings(module, path)
    assert found and all(f.endswith(why) for f in found), found


def test_every_module_has_a_layer() -> None:
    names = [module for module, _ in modules()]
    assert {layer_of(m) for m in names} == set(LAYERS)
    assert "services.simulation" in names and component_of("services.simulation") is None
