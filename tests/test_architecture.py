"""The layout's rules, checked on the source: what may import what.

- the stages are layers (:data:`LAYERS`): a module never imports one of a later stage, at module
  level or inside a function (imports under ``if TYPE_CHECKING:`` are for annotations only);
- a bundle is read only by ``mapping`` (which writes it), ``evaluation`` and ``apps`` (and the
  pipeline and the command line above them);
- no import circle between the library's modules, with nothing skipped;
- every name has one import path: no module-level ``__getattr__``, no name imported only to be
  re-exported (outside the public API and the subpackages' ``__init__``), no private name
  (``_x``) imported from another module;
- library modules never import the package's public API (``semantify/__init__.py``);
- docs/architecture.md lists every module of the tree.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "semantify"

#: the stages, first to last; a module belongs to the longest prefix listed
LAYERS: list[tuple[str, ...]] = [
    ("semantify.version", "semantify.errors", "semantify.limits", "semantify.progress", "semantify.registry",
     "semantify.hookspecs", "semantify.nets"),
    ("semantify.io",),
    ("semantify.interfaces",),
    ("semantify.models", "semantify.render", "semantify.scoring"),
    ("semantify.default_plugins",),
    ("semantify.plugins", "semantify.capabilities"),
    ("semantify.data",),
    ("semantify.selection",),
    ("semantify.mapping",),
    ("semantify.evaluation",),
    ("semantify.apps",),
    ("semantify.pipeline",),
    ("semantify.cli", "semantify.commands", "semantify.__main__", "semantify"),
]
#: the command line may use the public API (it is its first user)
CLI = ("semantify.cli", "semantify.commands", "semantify.__main__")
BUNDLE = "semantify.mapping.bundle"
BUNDLE_READERS = ("semantify.mapping", "semantify.evaluation", "semantify.apps", "semantify.pipeline", *CLI)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, ast.Module]:
    """Module name -> its parsed source (the trees are read, never changed)."""
    return dict(_parsed())


@functools.cache
def _parsed() -> dict[str, ast.Module]:
    # parsed once for the file's tests (each read every module: 0.5-1 s a test on a busy machine)
    return {module_name(p): ast.parse(p.read_text(encoding="utf-8")) for p in sorted(PACKAGE.rglob("*.py"))}


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    blocks = [n for n in ast.walk(tree) if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)]
    return {id(node) for block in blocks for stmt in block.body for node in ast.walk(stmt)}


def imports(tree: ast.Module) -> list[tuple[str, list[str], int]]:
    """Every ``(module, names, line)`` imported anywhere in the file (top level and in
    functions), but under ``if TYPE_CHECKING:``."""
    skip = _type_checking_nodes(tree)
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, [alias.name for alias in node.names], node.lineno))
    return out


def layer(name: str) -> int:
    best, found = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), i
    assert found >= 0, f"{name} is in no layer of LAYERS: add it"
    return found


def in_cli(name: str) -> bool:
    return name.startswith(CLI)


def import_graph() -> dict[str, set[str]]:
    """Library module -> the library modules it imports (anywhere in the file)."""
    return {name: set(edges) for name, edges in _import_graph().items()}


@functools.cache
def _import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph: dict[str, set[str]] = {}
    for name, tree in mods.items():
        edges = set()
        for target, names, _ in imports(tree):
            for candidate in [f"{target}.{n}" for n in names] + [target]:
                if candidate in mods and candidate != name:
                    edges.add(candidate)
                    break
        graph[name] = edges - {"semantify"}
    return graph


def test_every_module_is_in_a_stage_and_no_stage_imports_a_later_one():
    offenders = [
        f"{name} ({LAYERS[layer(name)][0]}) imports {target} ({LAYERS[layer(target)][0]})"
        for name, targets in import_graph().items()
        for target in targets
        if layer(target) > layer(name)
    ]
    assert not offenders, offenders


def test_the_stage_check_sees_a_later_import():
    assert layer("semantify.data.dataset") < layer("semantify.mapping.bundle")
    assert layer("semantify.models.lbs") > layer("semantify.interfaces") > layer("semantify.io.schema")
    assert layer("semantify.commands.fit") == len(LAYERS) - 1


def test_only_mapping_evaluation_and_apps_read_a_bundle():
    offenders = [f"{name} imports {BUNDLE}" for name, targets in import_graph().items()
                 if BUNDLE in targets and name != "semantify" and not name.startswith(BUNDLE_READERS)]
    assert not offenders, offenders


def test_library_modules_do_not_import_the_public_api():
    mods = modules()
    offenders = []
    for name, tree in mods.items():
        if in_cli(name) or name == "semantify":
            continue
        for target, names, _ in imports(tree):
            if target == "semantify" and not names:
                offenders.append(f"{name}: import semantify")
            elif target == "semantify":
                offenders += [f"{name}: from semantify import {n}" for n in names if f"semantify.{n}" not in mods]
    assert not offenders, offenders


def test_no_module_level_getattr_and_no_reexports():
    """One import path per name: a module-level ``__getattr__`` or a name imported and never used
    (kept for callers that import it from here) would be a second one. The public API
    (``semantify/__init__.py``) and a subpackage's ``__init__`` may export their names."""
    offenders = []
    for name, tree in modules().items():
        if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body):
            offenders.append(f"{name}: module-level __getattr__")
        if name == "semantify" or (PACKAGE / Path(*name.split(".")[1:]) / "__init__.py").exists():
            continue
        used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        used |= {n.value.id for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)}
        strings = " ".join(n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str))
        for node in tree.body:
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("semantify"):
                for alias in node.names:
                    bound = alias.asname or alias.name
                    if bound not in used and not re.search(rf"\b{re.escape(bound)}\b", strings):
                        offenders.append(f"{name}: imports {bound} from {node.module} and never uses it")
    assert not offenders, offenders


def test_no_private_name_is_imported_from_another_module():
    offenders = []
    library = {p: _parsed()[module_name(p)] for p in PACKAGE.rglob("*.py")}  # parsed once already
    for path in [*library, *ROOT.glob("plugins/*/semantify_*/*.py"), *ROOT.glob("examples/*/*/*.py")]:
        tree = library.get(path) or ast.parse(path.read_text(encoding="utf-8"))
        for target, names, line in imports(tree):
            if target.startswith("semantify"):
                offenders += [f"{path.relative_to(ROOT)}:{line} imports {target}.{n}" for n in names
                              if n.startswith("_") and not n.startswith("__")]
    assert not offenders, offenders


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


def test_docs_architecture_lists_every_module():
    """Each module of the tree appears in docs/architecture.md's tree, by its file name under its
    package's line (``io/`` ... ``atomic.py``), so the page cannot fall behind the code."""
    doc = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    block = doc.split("```")[1]
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.name == "__init__.py" and len(rel.parts) > 1:
            rel = rel.parent
        needle = (rel.name + "/") if rel.suffix != ".py" else rel.name
        section = block
        if len(rel.parts) > 1:  # under its package's heading: from "pkg/" to the next top-level entry
            start = re.search(rf"^  {re.escape(rel.parts[0])}/", block, re.M)
            if start is None:
                missing.append(str(rel))
                continue
            nxt = re.search(r"^  \S", block[start.end():], re.M)
            section = block[start.start(): start.end() + (nxt.start() if nxt else len(block))]
        if not re.search(rf"(?<![\w/]){re.escape(needle)}", section):
            missing.append(str(rel))
    assert not missing, f"docs/architecture.md does not list: {missing}"


#: built-in scorer and renderer names; only their own plugin modules may mention them in code
PART_NAMES = {"clip", "measure", "soft", "pyrender"}
#: where those names belong (``sampling``'s ``method="clip"`` is a way of clipping, not the scorer)
OWNERS = ("semantify.default_plugins", "semantify.render", "semantify.scoring", "semantify.models.sampling")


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
