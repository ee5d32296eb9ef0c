"""Project rules a reader relies on: one-way imports, and a format document that covers the schema."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from recorders.schema import MESSAGES, TOPICS

REPO = Path(__file__).resolve().parent.parent


LAYERS = {"gaps": 0, "recorders": 1, "replay": 2}  # each package may import only the ones below it


def _imports(path: Path):
    """(node, imported module name, at module level?) for every import of `path`."""
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node, a.name, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            name = node.module or ""
            if node.level:  # relative: inside the same package
                name = path.parent.name + "." + name
            yield node, name, id(node) in top


def test_imports_point_one_way_and_sit_at_module_level():
    """gaps <- recorders <- replay, and no import of our own packages hides in a function body."""
    for package, layer in LAYERS.items():
        for path in sorted((REPO / package).glob("*.py")):
            for node, name, at_top in _imports(path):
                root = name.split(".")[0]
                if root not in LAYERS:
                    continue
                assert LAYERS[root] <= layer, f"{package}/{path.name} imports {name}"
                assert at_top, f"{package}/{path.name}:{node.lineno} imports {name} inside a function"


def test_format_document_covers_every_topic_and_field():
    doc = (REPO / "docs" / "recording-format.md").read_text()
    for topic, kind in TOPICS.items():
        assert f"`{topic}`" in doc and f"### {kind}" in doc, topic
    for kind, fields in MESSAGES.items():
        if kind in ("Array", "NamedArray"):
            continue
        section = doc.split(f"### {kind}\n", 1)[1].split("\n### ", 1)[0]
        for name, _ in fields:
            assert f"`{name}`" in section, f"{kind}.{name} is not documented"


def test_top_level_is_as_agreed():
    allowed = {"pyproject.toml", "gaps", "recorders", "replay", "tests", "recordings", "docs", "benchmarks",
               "README.md", "Makefile", "constraints.txt", ".ci", ".gitignore"}
    import subprocess  # noqa: PLC0415

    tracked = subprocess.run(["git", "-C", str(REPO), "ls-files"], capture_output=True, text=True).stdout.split()
    if not tracked:  # not a git checkout
        return
    assert {path.split("/")[0] for path in tracked} <= allowed
