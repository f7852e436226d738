"""The structure check: import loops between product modules, modules over 450 lines, functions
over 80 lines, and product modules that import the research diagnostics (``toolchain.research``;
``RESEARCH_SHIMS`` may). Prints every violation and exits 1 if there is any.

An import counts wherever it is written (a function-level import is a dependency too), except
under ``if __name__ == "__main__":``, which runs only when the module is the program. A function's
length is its source lines, decorators and docstring included; functions listed in
``EXEMPT_FUNCTIONS`` (declarative tables and the numba kernel) are reported apart, not counted.

``python scripts/check_structure.py [--max-module 450] [--max-function 80]``
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("onboard", "sim", "toolchain", "calibration")
# functions that are a table or the simulator's numba kernel: long by nature
EXEMPT_FUNCTIONS = frozenset({"sim.physics.kernel.cable_step", "onboard.bus.dbc_gen.database"})
RESEARCH = "toolchain.research"
# modules outside it that may import it: the old command name of the C-step check, which the
# committed results record
RESEARCH_SHIMS = frozenset({"toolchain.realise"})


@dataclass(frozen=True)
class Report:
    loops: list[list[str]]
    long_modules: list[tuple[str, int]]
    long_functions: list[tuple[str, int]]
    exempt: list[tuple[str, int]]
    research_imports: list[tuple[str, str]] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.loops or self.long_modules or self.long_functions or self.research_imports)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            out[module_name(p, root)] = p
    return out


def imports_of(name: str, tree: ast.AST, known: set[str], is_package: bool) -> set[str]:
    """The product modules ``name`` imports (the longest known prefix of each import)."""
    base = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()

    def add(target: str) -> None:
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)

    for node in _walk_outside_main(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = base
                for _ in range(node.level - 1):
                    pkg = pkg.rpartition(".")[0]
                mod = f"{pkg}.{node.module}" if node.module else pkg
            else:
                mod = node.module or ""
            for a in node.names:  # "from pkg import module" names a module
                full = f"{mod}.{a.name}"
                add(full if full in known else mod)
    return found


def _main_guard(node: ast.AST) -> bool:
    """``if __name__ == "__main__":``: run as a program, never when imported."""
    t = node.test if isinstance(node, ast.If) else None
    return (
        isinstance(t, ast.Compare)
        and isinstance(t.left, ast.Name)
        and t.left.id == "__name__"
        and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in t.comparators)
    )


def _walk_outside_main(tree: ast.AST) -> list[ast.AST]:
    """Every node except those under a main guard (a module run as a program may delegate to
    another that imports it: no loop when either is imported)."""
    out, todo = [], [tree]
    while todo:
        node = todo.pop()
        out.append(node)
        todo.extend(c for c in ast.iter_child_nodes(node) if not _main_guard(c))
    return out


def loops(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def check(root: Path = ROOT, max_module: int = 450, max_function: int = 80) -> Report:
    mods = modules(root)
    known = set(mods)
    graph: dict[str, set[str]] = {}
    long_modules: list[tuple[str, int]] = []
    long_functions: list[tuple[str, int]] = []
    exempt: list[tuple[str, int]] = []
    for name, path in mods.items():
        text = path.read_text()
        tree = ast.parse(text, str(path))
        graph[name] = imports_of(name, tree, known, path.name == "__init__.py")
        n = len(text.splitlines())
        if n > max_module:
            long_modules.append((name, n))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                length = (node.end_lineno or node.lineno) - first + 1
                if length > max_function:
                    qual = f"{name}.{node.name}"
                    (exempt if qual in EXEMPT_FUNCTIONS else long_functions).append((qual, length))
    key = lambda item: (-item[1], item[0])  # noqa: E731
    research = sorted(
        (m, d)
        for m, deps in graph.items()
        if not _in(m, RESEARCH) and m not in RESEARCH_SHIMS
        for d in deps
        if _in(d, RESEARCH)
    )
    return Report(loops(graph), sorted(long_modules, key=key), sorted(long_functions, key=key),
                  sorted(exempt, key=key), research)  # fmt: skip


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python scripts/check_structure.py", description=__doc__)
    ap.add_argument("--max-module", type=int, default=450, help="lines per module at most")
    ap.add_argument("--max-function", type=int, default=80, help="lines per function at most")
    a = ap.parse_args(argv)
    r = check(ROOT, a.max_module, a.max_function)
    for comp in r.loops:
        print(f"import loop: {' <-> '.join(comp)}")
    for name, n in r.long_modules:
        print(f"module over {a.max_module} lines: {name} ({n})")
    for name, n in r.long_functions:
        print(f"function over {a.max_function} lines: {name} ({n})")
    for name, n in r.exempt:
        print(f"(exempt) {name} ({n} lines)")
    for name, dep in r.research_imports:
        print(f"product module imports a research diagnostic: {name} -> {dep}")
    print(
        f"{len(r.loops)} import loops, {len(r.long_modules)} modules over {a.max_module} lines, "
        f"{len(r.long_functions)} functions over {a.max_function} lines, "
        f"{len(r.research_imports)} imports of {RESEARCH} from the product"
    )
    return 0 if r.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
