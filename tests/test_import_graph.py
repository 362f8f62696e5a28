"""The layering rules of scripts/import_graph.py hold on the product, and its checker catches each kind of
violation in a small synthetic tree (a circle, a runtime module importing the CLI or a driver, a package too big)."""

import importlib.util
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
ig = importlib.util.module_from_spec(spec)
sys.modules["import_graph"] = ig  # its dataclass looks its module up there
spec.loader.exec_module(ig)


def write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def tree(tmp_path: Path, extra: dict[str, str]) -> list[str]:
    """The checker's violations on a tree of five packages of about equal size (a fifth of the lines each) plus
    `extra`'s files."""
    body = "".join(f"x{i} = {i}\n" for i in range(20))
    files = {"cell/__init__.py": "", "cell/daemon.py": "from cell import loop\n", "cell/loop.py": "import drivers.base\n" + body,
             "cell/cli/__init__.py": "", "cell/cli/main.py": "from cell.loop import x1\n" + body,
             "drivers/__init__.py": "", "drivers/base.py": body, "drivers/ur.py": "from drivers.base import x1\n",
             "store/__init__.py": "", "store/record.py": body, "settings/__init__.py": "", "settings/base.py": body}
    g = ig.scan(write(tmp_path, {**files, **extra}), packages=("cell", "drivers", "store", "settings"), script_dirs=())
    return ig.violations(g)


def test_the_product_keeps_the_rules():
    g = ig.scan()
    assert ig.violations(g) == []
    assert g.package_of["cell.loop"] == "cell" and g.package_of["cell.cli.main"] == "cell.cli"
    assert g.package_of[ig.RUNTIME_ENTRY] == "cell"  # so the rule on what the daemon imports was applied
    assert "cell.safety" in g.imports["cell.loop"]  # a real edge was seen, so the empty list means something


def test_check_exits_zero_on_the_product():
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py"), "--check"], capture_output=True,
                         text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr


def test_the_synthetic_tree_is_clean(tmp_path):
    assert tree(tmp_path, {}) == []


def test_a_runtime_module_importing_the_cli_is_named(tmp_path):
    found = tree(tmp_path, {"cell/loop.py": "def f():\n    from cell.cli.main import x1\n"})
    assert any("runtime module cell.loop imports cell.cli.main" in v for v in found), found


def test_a_runtime_module_importing_a_driver_implementation_is_named(tmp_path):
    found = tree(tmp_path, {"cell/hardware.py": "from drivers import ur\n"})
    assert any("runtime module cell.hardware imports drivers.ur, a driver implementation" in v for v in found), found


def test_a_runtime_module_the_daemon_never_imports_is_named(tmp_path):
    found = tree(tmp_path, {"cell/benchmark.py": "from cell.loop import x1\n"})
    assert found == ["runtime module cell.benchmark is not imported by cell.daemon, directly or not: it belongs above the runtime"]


def test_a_circle_between_packages_is_named(tmp_path):
    found = tree(tmp_path, {"store/files.py": "import cell.loop\n", "cell/hardware.py": "from store.record import x1\n"})
    assert "import circle between packages: cell, store (each reaches the others)" in found, found


def test_a_circle_between_modules_is_named(tmp_path):
    found = tree(tmp_path, {"store/a.py": "import store.b\n", "store/b.py": "from store import a\n"})
    assert "import circle between modules: store.a, store.b (each reaches the others)" in found, found


def test_a_package_may_import_its_own_subpackage_both_ways(tmp_path):
    found = tree(tmp_path, {"cell/cli/util.py": "x = 1\n", "cell/control.py": "from cell.cli.util import x\n"})
    assert not any("circle" in v for v in found), found
    assert any("runtime module cell.control imports cell.cli.util" in v for v in found), found  # the runtime rule still holds


def test_a_package_over_a_quarter_of_the_lines_is_named(tmp_path):
    found = tree(tmp_path, {"store/big.py": "y = 0\n" * 200})
    assert any(v.startswith("package store holds") and "over 25%" in v for v in found), found


def test_check_exits_one_naming_each_violation(tmp_path):
    write(tmp_path, {"cell/__init__.py": "", "cell/loop.py": "import cell.cli.main\nimport sim_drivers.world\n",
                     "cell/cli/__init__.py": "", "cell/cli/main.py": "x = 1\n", "sim_drivers/__init__.py": "",
                     "sim_drivers/world.py": "x = 1\n"})
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py"), "--check", "--root", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert "runtime module cell.loop imports cell.cli.main" in res.stderr, res.stderr
    assert "runtime module cell.loop imports sim_drivers.world, a driver implementation" in res.stderr, res.stderr
    assert not (tmp_path / "docs").exists()  # --check writes nothing


def test_every_bench_script_is_a_thin_entry_point_into_evaluation():
    """bench/*.py: no sys.path edit, nothing imported but sys and one cell.evaluation module's `main`, which exists."""
    import ast

    scripts = sorted((ROOT / "bench").glob("*.py"))
    assert len(scripts) >= 10
    for path in scripts:
        tree = ast.parse(path.read_text())
        assert "sys.path" not in ast.unparse(tree), path.name
        froms = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        plain = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert plain == ["sys"] and len(froms) == 1 and [a.name for a in froms[0].names] == ["main"], path.name
        module = froms[0].module
        assert module.startswith("cell.evaluation."), (path.name, module)
        body = ast.parse((ROOT / (module.replace(".", "/") + ".py")).read_text()).body
        assert any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in body), module


def test_the_drawing_in_docs_is_the_one_the_code_gives():
    """docs/imports.md is generated: a stale drawing (a module moved, a violation fixed) fails here, naming the fix."""
    g = ig.scan(ROOT)
    want = ig.markdown(g, ig.violations(g))
    assert (ROOT / ig.OUT).read_text(encoding="utf-8") == want, "docs/imports.md is stale: run python scripts/import_graph.py"
