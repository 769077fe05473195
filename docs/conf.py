"""Sphinx configuration of the documentation site: `./hilw docs` builds it into build/docs, warnings as errors.

Sphinx, because the two references come from the code itself: sphinx-argparse renders the `hil` parsers
(`hil.commands.cli.build_parser`), so no flag can be missing from the CLI reference, and autodoc and
autosummary import the real modules for the API reference. The pages are Markdown (MyST).
"""

from __future__ import annotations

import argparse
import ast
import html
import importlib
import pkgutil
import re
from pathlib import Path
from typing import Any

from sphinx.util import logging

import hil
from hil.commands.cli import build_parser

log = logging.getLogger(__name__)

project = "BAORNN HIL"
author = "The baornn-hil authors"
release = version = hil.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinxarg.ext",
    "myst_parser",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
# matrix/ and analysis/ hold the outputs of runs the pages quote (tables, CSV, JSON, figures), not pages
exclude_patterns = ["_build", "matrix", "analysis"]

html_theme = "furo"
html_title = f"BAORNN HIL {release}"

autodoc_default_options = {"show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
# the docstrings write code in single backticks, as the Markdown pages do
default_role = "code"
# "--wire" in help text and prose stays two hyphens, not an en dash
smartquotes = False

myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]


# The API reference: a page per module of each layer, written at every build into reference/_api/ (not
# committed), so a new module is in it without an edit here. A page documents the names the module's
# `__all__` lists and defines itself: a package's re-exports are documented once, where they are defined.
LAYERS = {
    "schemas": ("The messages", ["schemas"]),
    "library": ("The library", ["hil"]),
    "components": ("The components", ["services"]),
    "commands": ("The commands", ["hil.commands"]),
}
API = Path(__file__).parent / "reference" / "_api"


def _modules(package: str) -> list[str]:
    root = importlib.import_module(package)
    found = [package]
    for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
        leaf = info.name.rsplit(".", 1)[1]
        if not leaf.startswith("_"):
            found.append(info.name)
    return found


def _defined(module: Any) -> list[str]:
    source = Path(module.__file__).read_text()
    names = []
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
    exported = getattr(module, "__all__", None)
    if exported is None:
        return [n for n in names if not n.startswith("_")]
    return [n for n in exported if n in names and not n.startswith("__")]


def _rst(title: str, body: str) -> str:
    return f"{title}\n{'=' * len(title)}\n\n{body}\n"


def write_api(_app: object) -> None:
    API.mkdir(parents=True, exist_ok=True)
    for old in API.glob("*.rst"):
        old.unlink()
    commands = set(_modules("hil.commands"))
    for layer, (title, packages) in LAYERS.items():
        names = sorted({m for p in packages for m in _modules(p)})
        if layer == "library":
            names = [m for m in names if m not in commands]
        for name in names:
            members = _defined(importlib.import_module(name))
            option = f"\n   :members: {', '.join(members)}" if members else ""
            (API / f"{name}.rst").write_text(_rst(name, f".. automodule:: {name}{option}"))
        toc = "".join(f"\n   {name}" for name in names)
        (API / f"layer-{layer}.rst").write_text(_rst(title, f".. toctree::\n   :maxdepth: 1\n{toc}"))


def check_cli(app: Any, exception: Exception | None) -> None:
    """A warning (an error under -W) for any subcommand or flag of `hil` missing from its page."""
    page = Path(app.outdir) / "reference" / "cli.html"
    if exception is not None or app.builder.name != "html" or not page.exists():
        return
    text = page.read_text()
    (sub,) = (a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    starts = {name: text.find(f'<section id="hil-{name}">') for name in sub.choices}
    for name, parser in sub.choices.items():
        if starts[name] < 0:
            log.warning("the CLI reference has no section for `hil %s`", name)
            continue
        later = [s for s in starts.values() if s > starts[name]]
        section = html.unescape(re.sub(r"<[^>]+>", "", text[starts[name] : min(later, default=len(text))]))
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue  # -h is every command's, and the page leaves it out
            for flag in action.option_strings or [action.metavar or action.dest]:
                if flag not in section:
                    log.warning("the CLI reference has no %s for `hil %s`", flag, name)


def setup(app: Any) -> None:
    app.connect("builder-inited", write_api)
    app.connect("build-finished", check_cli)
