"""The layout's rules, checked on the source: what may import what.

- ``semantify/apps/`` is imported only by ``semantify/commands/`` (and other apps);
- library modules never import the package's public API (``semantify/__init__.py``): they
  import the module that defines a name (``from semantify.plugins import build``);
- no import circle between the library's modules, at module level or inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "semantify"
#: the command line may use the public API (it is its first user)
CLI = ("cli", "commands")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, ast.Module]:
    return {module_name(p): ast.parse(p.read_text(encoding="utf-8")) for p in sorted(PACKAGE.rglob("*.py"))}


def imports(tree: ast.Module) -> list[tuple[str, list[str]]]:
    """Every ``(module, names)`` imported anywhere in the file (top level and in functions), but
    in a module-level ``__getattr__``: that only re-exports names that moved to another module."""
    shims = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "__getattr__"]
    skip = {id(node) for shim in shims for node in ast.walk(shim)}
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, [alias.name for alias in node.names]))
    return out


def in_cli(name: str) -> bool:
    return name.split(".")[1] in CLI if name.count(".") >= 1 else False


def test_apps_are_imported_only_by_commands_and_apps():
    offenders = [
        f"{name} imports {target}"
        for name, tree in modules().items()
        for target, _ in imports(tree)
        if target.startswith("semantify.apps") and not (in_cli(name) or name.startswith("semantify.apps"))
    ]
    assert not offenders, offenders


def test_library_modules_do_not_import_the_public_api():
    mods = modules()
    offenders = []
    for name, tree in mods.items():
        if in_cli(name) or name == "semantify":
            continue
        for target, names in imports(tree):
            if target == "semantify" and not names:
                offenders.append(f"{name}: import semantify")
            elif target == "semantify":
                offenders += [f"{name}: from semantify import {n}" for n in names if f"semantify.{n}" not in mods]
    assert not offenders, offenders


def import_graph() -> dict[str, set[str]]:
    """Library module -> the library modules it imports (anywhere in the file)."""
    mods = modules()
    graph: dict[str, set[str]] = {}
    for name, tree in mods.items():
        edges = set()
        for target, names in imports(tree):
            for candidate in [f"{target}.{n}" for n in names] + [target]:
                if candidate in mods and candidate != name:
                    edges.add(candidate)
                    break
        graph[name] = edges - {"semantify"}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_circle_between_library_modules():
    graph = {n: e for n, e in import_graph().items() if not in_cli(n)}
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_the_circle_check_finds_a_circle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


#: built-in scorer and renderer names; only their own plugin modules may mention them in code
PART_NAMES = {"clip", "measure", "soft", "pyrender"}
#: where those names belong (``sampling``'s ``method="clip"`` is a way of clipping, not the scorer)
OWNERS = ("semantify.default_plugins", "semantify.render", "semantify.scoring", "semantify.sampling")


def test_no_scorer_or_renderer_is_recognised_by_its_name():
    """Capabilities are data (``needs_images``, ``differentiable``): code outside a part's own
    plugin never compares a name with ``"measure"``, ``"clip"``, ``"soft"``..."""
    offenders = []
    for name, tree in modules().items():
        if name.startswith(OWNERS):
            continue
        for node in ast.walk(tree):
            if not isinstance(node, ast.Compare):
                continue
            operands = [node.left, *node.comparators]
            consts = [c for o in operands for c in ([o] if isinstance(o, ast.Constant) else getattr(o, "elts", []))]
            hit = [c.value for c in consts if isinstance(c, ast.Constant) and c.value in PART_NAMES]
            if hit:
                offenders.append(f"{name}:{node.lineno} compares with {hit[0]!r}")
    assert not offenders, offenders
