"""Which modules import which, read from the source (every import statement, those under TYPE_CHECKING and
inside functions included): the runtime's config and hardware modules name no driver, and the drivers'
imports go one way."""

import ast

import pytest

from conftest import ROOT

# A driver implementation, real or simulated: any module of these, bar the drivers' shared pieces.
DRIVER_IMPLEMENTATIONS = ("sim_drivers", "drivers.ur", "drivers.realsense", "drivers.oak")


def imports(path) -> set[str]:
    """The modules a source file imports (absolute names; `from a import b` counts as a and as a.b)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_the_runtimes_config_or_hardware_imports_no_driver_implementation():
    for name in ("config", "hardware"):
        found = sorted(m for m in imports(ROOT / "cell" / f"{name}.py") if m.startswith(DRIVER_IMPLEMENTATIONS))
        assert found == [], f"cell/{name}.py imports {found}"


@pytest.mark.parametrize("package", ["drivers", "sim_drivers"])
def test_driver_package_has_no_import_circle(package):
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
               for p in (ROOT / package).rglob("*.py")}
    edges = {m: {n for n in imports(p) if n in modules and n != m} for m, p in modules.items()}
    circles = sorted(f"{a} <-> {b}" for a in edges for b in edges[a] if a < b and a in edges[b])
    assert circles == []  # two-module circles first: they are the ones the drivers had

    def reaches(start, goal, seen):
        return any(n == goal or (n not in seen and reaches(n, goal, seen | {n})) for n in edges[start])

    assert [m for m in modules if reaches(m, m, {m})] == []
