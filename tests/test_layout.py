"""Project rules a reader relies on: one-way imports, and a format document that covers the schema."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from recorders.schema import MESSAGES, TOPICS

REPO = Path(__file__).resolve().parent.parent


def test_algorithm_modules_never_import_recorders_or_replay():
    for path in sorted((REPO / "gaps").glob("*.py")):
        if path.name == "cli.py":  # the composition root wires recorders to the algorithm
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                assert not re.match(r"(recorders|replay)(\.|$)", name), f"{path.name} imports {name}"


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
