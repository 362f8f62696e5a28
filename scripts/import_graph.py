"""The product's import graph, from the code: which package imports which, how many lines each holds, and
the layering rules checked on it. Writes docs/imports.md (a Mermaid drawing, a table, the checks).

    python scripts/import_graph.py            # write docs/imports.md, print the violations (exit 1 if any)
    python scripts/import_graph.py --check    # only check: exit 1 naming each violation

A package is a folder with an `__init__.py` (subpackages count on their own: `cell` is the runtime's modules,
`cell.cli` the CLI's); bench/ is one more, its scripts. Every `import` statement counts, a function's lazy
import and a type checker's (`if TYPE_CHECKING:`) included; a module named in a string and loaded by
importlib (the CLI's command modules, drivers.registry's driver packages) is a plugin, not an edge. The
rules (DESIGN.md, issue 23):
- no import circle between modules, nor between packages (a package and its own subpackage may use each
  other, one room in two folders: the mutual pairs are listed; the CLI, bring-up, evaluation and the tools are
  rooms of their own, and the next rule keeps the runtime from importing them);
- no runtime module (cell/*.py) imports the CLI, bring-up, evaluation, the tools, or a driver implementation
  (sim_drivers, or drivers/* other than the contracts and the kind registry: RUNTIME_MAY_USE), and each is
  imported by the daemon, directly or not (a module it never uses belongs in a room above the runtime);
- no package holds more than a quarter of the product's lines.
Standard library only (ast), so it runs before anything is installed.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "drivers", "kinematics", "model", "settings", "sim_drivers", "store")  # pyproject's packages
SCRIPT_DIRS = ("bench",)  # folders of scripts, each one node
RUNTIME = "cell"
RUNTIME_ENTRY = "cell.daemon"  # what runs a cell: every runtime module is imported by it, directly or not
ABOVE_RUNTIME = ("cell.cli", "cell.bringup", "cell.evaluation", "cell.tools")  # and their subpackages
IMPLEMENTATIONS = ("drivers", "sim_drivers")  # driver implementations live here, real and simulated
# contracts (drivers.path: what a blended path of Arm.move_path means), sections, kinds
RUNTIME_MAY_USE = ("drivers", "drivers.base", "drivers.path", "drivers.config", "drivers.registry")
MAX_SHARE = 0.25
OUT = Path("docs") / "imports.md"


@dataclass
class Graph:
    package_of: dict[str, str] = field(default_factory=dict)  # module -> its package
    lines: dict[str, int] = field(default_factory=dict)  # module -> lines
    imports: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))  # module -> product modules

    def edges(self) -> dict[str, set[str]]:
        """Package -> the other packages its modules import."""
        out: dict[str, set[str]] = {p: set() for p in self.package_of.values()}
        for mod, targets in self.imports.items():
            for t in targets:
                if self.package_of[t] != self.package_of[mod]:
                    out[self.package_of[mod]].add(self.package_of[t])
        return out

    def package_lines(self) -> dict[str, int]:
        out: dict[str, int] = defaultdict(int)
        for mod, n in self.lines.items():
            out[self.package_of[mod]] += n
        return dict(out)


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def scan(root: Path = ROOT, packages=PACKAGES, script_dirs=SCRIPT_DIRS) -> Graph:
    g = Graph()
    files: dict[str, Path] = {}
    for top in packages:
        if not (root / top).is_dir():
            continue
        for path in sorted((root / top).rglob("*.py")):
            if "__pycache__" in path.parts or not (path.parent / "__init__.py").exists():
                continue
            mod = module_name(root, path)
            files[mod] = path
            g.package_of[mod] = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    for d in script_dirs:
        for path in sorted((root / d).glob("*.py")):
            mod = f"{d}.{path.stem}"
            files[mod], g.package_of[mod] = path, d
    for mod, path in files.items():
        text = path.read_text(encoding="utf-8")
        g.lines[mod] = len(text.splitlines())
        for node in ast.walk(ast.parse(text, filename=str(path))):
            for target in imported(node, g.package_of):
                if target != mod:
                    g.imports[mod].add(target)
    return g


def imported(node: ast.AST, known: dict[str, str]) -> list[str]:
    """The product modules an import statement names: `from a import b` is module a.b when that exists, else a."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
        names = [f"{node.module}.{a.name}" for a in node.names]
    else:
        return []
    out = []
    for name in names:
        while name and name not in known:  # `import a.b.c` names a.b.c; `from a import f` names a
            name = name.rpartition(".")[0]
        if name:
            out.append(name)
    return out


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one package (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def nested(a: str, b: str) -> bool:
    """One of the two packages is a subpackage of the other."""
    return a.startswith(b + ".") or b.startswith(a + ".")


def mutual_nested(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """(package, its subpackage) pairs that import each other: allowed, but shown."""
    return sorted((a, b) for a in edges for b in edges[a] if b.startswith(a + ".") and a in edges.get(b, ()))


def package_circles(edges: dict[str, set[str]]) -> list[list[str]]:
    return circles({a: {b for b in bs if not nested(a, b)} for a, bs in edges.items()})


def module_circles(g: Graph) -> list[list[str]]:
    return circles({m: set(g.imports.get(m, ())) for m in g.package_of})


def within(name: str, packages) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def runtime_violations(g: Graph) -> list[str]:
    out = []
    for mod in sorted(m for m, p in g.package_of.items() if p == RUNTIME):
        for t in sorted(g.imports.get(mod, ())):
            if within(t, ABOVE_RUNTIME):
                out.append(f"runtime module {mod} imports {t} ({g.package_of[t]} is above the runtime)")
            elif within(t, IMPLEMENTATIONS) and t not in RUNTIME_MAY_USE:
                out.append(f"runtime module {mod} imports {t}, a driver implementation (use drivers.base and drivers.registry)")
    return out


def unused_by_the_runtime(g: Graph) -> list[str]:
    """Runtime modules the daemon never imports, directly or not (the package's own __init__ aside)."""
    if RUNTIME_ENTRY not in g.package_of:
        return []
    seen, todo = set(), [RUNTIME_ENTRY]
    while todo:
        mod = todo.pop()
        if mod not in seen:
            seen.add(mod)
            todo += [t for t in g.imports.get(mod, ()) if g.package_of[t] == RUNTIME]
    return [f"runtime module {m} is not imported by {RUNTIME_ENTRY}, directly or not: it belongs above the runtime"
            for m in sorted(m for m, p in g.package_of.items() if p == RUNTIME and m != RUNTIME and m not in seen)]


def size_violations(g: Graph) -> list[str]:
    per = g.package_lines()
    total = sum(per.values())
    return [f"package {p} holds {n} of {total} lines ({n / total:.0%}, over {MAX_SHARE:.0%})"
            for p, n in sorted(per.items()) if n > MAX_SHARE * total]


def violations(g: Graph) -> list[str]:
    out = [f"import circle between modules: {', '.join(c)} (each reaches the others)" for c in module_circles(g)]
    out += [f"import circle between packages: {', '.join(c)} (each reaches the others)" for c in package_circles(g.edges())]
    return out + runtime_violations(g) + unused_by_the_runtime(g) + size_violations(g)


def node_id(package: str) -> str:
    return package.replace(".", "_")


def markdown(g: Graph, found: list[str]) -> str:
    edges, per = g.edges(), g.package_lines()
    total = sum(per.values())
    modules: dict[str, int] = defaultdict(int)
    for p in g.package_of.values():
        modules[p] += 1
    lines = ["# Package imports", "",
             "Generated from the code by `python scripts/import_graph.py` (do not edit; rerun it). An arrow `a --> b`: a module",
             "of package `a` imports one of `b`. A subpackage is its own node (`cell` is the runtime's own modules); each",
             "package's docstring says what it owns, and docs/architecture.md walks a poke and a retrain through the modules.", "",
             "```mermaid", "graph LR"]
    by_top: dict[str, list[str]] = defaultdict(list)
    for p in sorted(edges):
        by_top[p.split(".")[0]].append(p)
    for top, members in by_top.items():  # a top-level package and its subpackages drawn in one box
        if len(members) > 1:
            lines.append(f'    subgraph {node_id(top)}_box["{top}/"]')
        lines += [f'    {"    " if len(members) > 1 else ""}{node_id(p)}["{p + " (runtime)" if p == RUNTIME else p}"]' for p in members]
        if len(members) > 1:
            lines.append("    end")
    for p in sorted(edges):
        for q in sorted(edges[p]):
            lines.append(f"    {node_id(p)} --> {node_id(q)}")
    lines += ["```", "", f"## Lines per package ({total:,} in all; each package's own modules, not its subpackages')", "",
              "| package | modules | lines | share |", "|---|---:|---:|---:|"]
    for p, n in sorted(per.items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"| `{p}` | {modules[p]} | {n:,} | {n / total:.1%} |")
    lines += ["", "## Checks (`python scripts/import_graph.py --check`)", "",
              "- no import circle between modules, nor between packages; a package and its own subpackage may import each"
              " other (one room in two folders), here: " + (", ".join(f"`{a}` and `{b}`" for a, b in mutual_nested(edges)) or "none") + ";",
              "- no runtime module (`cell/*.py`) imports " + ", ".join(f"`{p}`" for p in ABOVE_RUNTIME)
              + " or a driver implementation (`sim_drivers`, `drivers.*` other than "
              + ", ".join(f"`{p}`" for p in RUNTIME_MAY_USE) + f"), and each is imported by `{RUNTIME_ENTRY}`, directly or not;",
              f"- no package holds more than {MAX_SHARE:.0%} of the lines.", ""]
    lines += [f"Violations: {len(found)}.", ""] + [f"- {v}" for v in found]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check the rules (exit 1 naming each violation)")
    ap.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this script's)")
    args = ap.parse_args(argv)
    g = scan(args.root)
    found = violations(g)
    if not args.check:
        (args.root / OUT).write_text(markdown(g, found), encoding="utf-8")
        print(f"wrote {OUT}: {len(set(g.package_of.values()))} packages, {sum(g.lines.values()):,} lines")
    for v in found:
        print(f"import_graph: {v}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
