"""The type stubs name exactly what the compiled module has."""

import ast
from pathlib import Path

import krarup._krarup as core

STUB = Path(__file__).resolve().parents[1] / "python" / "krarup" / "_krarup.pyi"


def _stub_names():
    tree = ast.parse(STUB.read_text())
    top, members = set(), {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            top.add(node.name)
            members[node.name] = {
                n.name if isinstance(n, ast.FunctionDef) else n.target.id
                for n in node.body
                if isinstance(n, (ast.FunctionDef, ast.AnnAssign))
            }
        elif isinstance(node, ast.FunctionDef):
            top.add(node.name)
        elif isinstance(node, ast.AnnAssign):
            top.add(node.target.id)
    return top, members


def test_stub_lists_every_public_name_of_the_module():
    top, _ = _stub_names()
    public = {n for n in dir(core) if not n.startswith("_")} | {"__version__"}
    assert top == public


def test_stub_lists_every_member_of_the_classes():
    _, members = _stub_names()
    for cls in ("Project", "Result"):
        public = {n for n in dir(getattr(core, cls)) if not n.startswith("_")}
        assert members[cls] == public, cls
