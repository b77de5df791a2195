"""Routes validate, call the storage layer and map its answers: they run no query, and
they spell no vocabulary as a regular expression (the enums say what is allowed)."""

from __future__ import annotations

import ast
from pathlib import Path

ROUTES = Path(__file__).resolve().parents[2] / "app" / "api" / "routes"
#: Session methods that read or write rows; commit, rollback and close are the route's own.
QUERIES = {"get", "execute", "scalar", "scalars", "query", "add", "delete", "merge", "flush"}
#: Queries still in a route, each named with the function that holds it.
STILL_IN_ROUTES = {
    ("auth.py", "login", "get"),  # the token's user
    ("auth.py", "login", "execute"),  # consuming a one-time token (a conditional UPDATE)
}


def _session_names(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> set[str]:
    """The parameters of ``fn`` annotated as a database session."""
    names = set()
    for arg in fn.args.args + fn.args.kwonlyargs:
        text = ast.unparse(arg.annotation) if arg.annotation is not None else ""
        if text in ("DbSession", "Session"):
            names.add(arg.arg)
    return names


def _queries() -> set[tuple[str, str, str]]:
    found = set()
    for path in sorted(ROUTES.glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            sessions = _session_names(fn) | {"db"}
            for node in ast.walk(fn):
                if (
                    isinstance(node, ast.Call)
                    and isinstance(node.func, ast.Attribute)
                    and isinstance(node.func.value, ast.Name)
                    and node.func.value.id in sessions
                    and node.func.attr in QUERIES
                ):
                    found.add((path.name, fn.name, node.func.attr))
    return found


def test_routes_run_no_query() -> None:
    assert _queries() == STILL_IN_ROUTES


def test_routes_import_no_query_builder() -> None:
    """``select``, ``update``, ``func``... belong to app/storage; a route may name the
    ``Session`` type only."""
    bad = []
    for path in sorted(ROUTES.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sqlalchemy"):
                names = {a.name for a in node.names}
                if not (node.module == "sqlalchemy.orm" and names == {"Session"}):
                    bad.append((path.name, node.module, sorted(names)))
    assert bad == [("auth.py", "sqlalchemy", ["update"])]


def test_no_vocabulary_is_spelt_as_a_pattern() -> None:
    """A query or form field of a fixed set of values is typed by its enum (OpenAPI lists
    it, and vocab.js is made from OpenAPI), never by a ``pattern="^(a|b)$"``."""
    hits = []
    for path in sorted(ROUTES.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.keyword) and node.arg == "pattern":
                value = node.value
                if isinstance(value, ast.Constant) and "|" in str(value.value):
                    hits.append((path.name, node.lineno, value.value))
    assert hits == []
