"""The package's layers (issue 14): a module imports only its own layer or lower ones, with no import cycle.

Every module of the package is parsed with ``ast``; its imports of package modules are sorted into three kinds:
``runtime`` (module level, outside ``if TYPE_CHECKING:``), ``typing`` (inside ``if TYPE_CHECKING:``, never run)
and ``lazy`` (inside a function or method body, run on the first call). Runtime and lazy imports must point to
the module's own layer or lower; typing imports may point anywhere (they are annotations only). Runtime imports
have no cycle, and every lazy import carries a ``# lazy: <reason>`` comment.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

import doe_mpc_cvx

# its module fixture is built once: the whole file runs on one xdist worker (make test: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("architecture")

PACKAGE = "doe_mpc_cvx"
ROOT = Path(doe_mpc_cvx.__file__).parent

#: Layer of each module, bottom to top; a subpackage's modules (and its ``__init__``) share its layer.
LAYERS: dict[str, int] = {
    # 0: foundation
    "errors": 0, "files": 0, "keys": 0, "untrusted": 0, "workers": 0, "version": 0,
    # 1: the models
    "models": 1,
    # 2: the maths
    "maths": 2,
    # 3: the figures
    "plots": 3,
    # 4: the controller, the online session and the closed loop
    "control": 4,
    # 5: identification, the information ceiling, the offline optimum
    "analysis": 5,
    # 6: the study kinds
    "studies": 6,
    # 7: the command line and the package's own names
    "cli": 7, "__main__": 7, "__init__": 7,
}

#: The DOE MPC controller's pieces (issue 14 item 2), each readable alone: the ``control`` modules each one may import
#: (at runtime or lazily). ``control.controller`` puts them together; none of them imports it or the session.
CONTROL_PIECES: dict[str, set[str]] = {
    "status": set(),  # the typed step status
    "working_set": set(),  # the KKT check of a guessed working set (the fast path's shortcut where H changes)
    "criteria": set(),  # the optimality criteria (one place to add one)
    "penalty": set(),  # r_min, the choice of r and the Hessian it makes
    "qp": set(),  # the condensed QP and its cvxpy statement (one place to add a cost term)
    "backends": {"fastqp", "qp", "settings", "status"},  # cvxpy's problem.solve and the DAQP fast path
    "settings": {"criteria", "penalty"},  # the model-independent options: defaults, meaning, checks
}


@dataclass(frozen=True)
class Import:
    source: str  # importing module, e.g. "doe_mpc_cvx.studies.runner"
    target: str  # imported package module, e.g. "doe_mpc_cvx.studies.cache"
    kind: str  # "runtime", "typing" or "lazy"
    line: int
    text: str  # the source line of the import statement (its first line)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE, *parts])


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def layer_of(module: str) -> int:
    parts = module.split(".")[1:]
    key = parts[0] if parts else "__init__"
    assert key in LAYERS, f"{module} has no layer in LAYERS: add it to the table"
    return LAYERS[key]


def all_modules() -> dict[str, Path]:
    return {module_name(path): path for path in sorted(ROOT.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _resolve(node: ast.ImportFrom | ast.Import, module: str, package: bool, known: set[str]) -> list[str]:
    """The package modules an import statement loads (``from .x import y`` is module ``x.y`` if that exists)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name.split(".")[0] == PACKAGE]
    if node.level == 0:
        if not (node.module or "").startswith(PACKAGE):
            return []
        base = node.module or ""
    else:
        parts = module.split(".") if package else module.split(".")[:-1]
        parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    targets = [base]
    targets += [f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known]
    return targets


def collect_imports() -> list[Import]:
    modules = all_modules()
    known = set(modules)
    found: list[Import] = []
    for module, path in modules.items():
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source, filename=str(path))

        def visit(node: ast.AST, kind: str, module: str = module, path: Path = path,
                  lines: list[str] = lines) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    for target in _resolve(child, module, is_package(path), known):
                        found.append(Import(module, target, kind, child.lineno, lines[child.lineno - 1]))
                elif isinstance(child, ast.If) and _is_type_checking(child.test):
                    for stmt in child.body:
                        visit(ast.Module(body=[stmt], type_ignores=[]), "typing" if kind == "runtime" else kind)
                    for stmt in child.orelse:
                        visit(ast.Module(body=[stmt], type_ignores=[]), kind)
                elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                    visit(child, "lazy")
                else:
                    visit(child, kind)

        visit(tree, "runtime")
    return found


@pytest.fixture(scope="module")
def imports() -> list[Import]:
    """Every import of the package (parsed when a test needs it, not when an xdist worker collects this file)."""
    return collect_imports()


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph, as its modules in order (first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def dfs(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (cycle := dfs(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (cycle := dfs(node)):
            return cycle
    return None


def runtime_graph(imports: list[Import]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for imp in imports:
        # a package's __init__ is loaded before any of its modules: an import of a parent package is not an edge
        if imp.kind == "runtime" and imp.target != imp.source and not imp.source.startswith(imp.target + "."):
            edges.setdefault(imp.source, set()).add(imp.target)
    return edges


def upward(imports: list[Import]) -> list[str]:
    return [f"{i.source}:{i.line} ({i.kind}, layer {layer_of(i.source)}) imports {i.target} "
            f"(layer {layer_of(i.target)}): {i.text.strip()}"
            for i in imports if i.kind != "typing" and layer_of(i.target) > layer_of(i.source)]


def unmarked_lazy(imports: list[Import]) -> list[str]:
    return sorted({f"{i.source}:{i.line}: {i.text.strip()}" for i in imports
                   if i.kind == "lazy" and "# lazy:" not in i.text})


def test_every_module_has_a_layer():
    for module in all_modules():
        layer_of(module)


def test_the_parser_sees_the_kinds_of_import(imports):
    kinds = {(i.source, i.target): i.kind for i in imports}
    assert kinds[("doe_mpc_cvx.studies.runner", "doe_mpc_cvx.studies.cache")] == "runtime"
    assert kinds[("doe_mpc_cvx.control.session", "doe_mpc_cvx.control.controller")] == "typing"
    assert kinds[("doe_mpc_cvx.control.result", "doe_mpc_cvx.plots")] == "lazy"
    assert len(imports) > 100


def test_no_import_cycle_among_runtime_imports(imports):
    cycle = find_cycle(runtime_graph(imports))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or ())


def test_no_module_imports_a_higher_layer(imports):
    bad = upward(imports)
    assert not bad, "imports of a higher layer:\n" + "\n".join(bad)


def test_every_function_level_import_of_the_package_says_why_it_is_lazy(imports):
    bad = unmarked_lazy(imports)
    assert not bad, "function-level imports without '# lazy: <reason>':\n" + "\n".join(bad)


@pytest.mark.parametrize("name", doe_mpc_cvx.__all__)
def test_every_exported_name_resolves(name):
    assert getattr(doe_mpc_cvx, name) is not None


def test_the_lazy_table_names_each_public_name_once_and_only_exported_ones():
    """A name listed under two modules resolves from the last one (``filter_for`` once did, and raised)."""
    names = [name for names in doe_mpc_cvx._LAZY.values() for name in names]
    assert len(names) == len(set(names)) and set(names) <= set(doe_mpc_cvx.__all__)


def test_the_checks_catch_a_violation():
    """A made-up cycle, an upward import and an unmarked lazy import are each reported."""
    fake = [
        Import("doe_mpc_cvx.models.base", "doe_mpc_cvx.control.controller", "runtime", 1, "from ..control import x"),
        Import("doe_mpc_cvx.control.controller", "doe_mpc_cvx.models.base", "runtime", 1, "from ..models import y"),
        Import("doe_mpc_cvx.maths.signals", "doe_mpc_cvx.errors", "lazy", 9, "    from ..errors import E"),
    ]
    assert find_cycle(runtime_graph(fake)) is not None
    assert len(upward(fake)) == 1 and "models.base" in upward(fake)[0]
    assert unmarked_lazy(fake) == ["doe_mpc_cvx.maths.signals:9: from ..errors import E"]


def test_the_controller_pieces_import_only_the_pieces_they_build_on(imports):
    bad = []
    for imp in imports:
        source, target = imp.source.split("."), imp.target.split(".")
        if imp.kind == "typing" or source[:2] != [PACKAGE, "control"] or source[-1] not in CONTROL_PIECES:
            continue
        if target[:2] == [PACKAGE, "control"] and len(target) > 2 and target[2] not in CONTROL_PIECES[source[-1]]:
            bad.append(f"{imp.source}:{imp.line}: {imp.text.strip()}")
    assert not bad, "a controller piece imports a control module it should not:\n" + "\n".join(bad)
    assert set(CONTROL_PIECES) <= {module.split(".")[-1] for module in all_modules()}
