"""The package graph is a DAG (docs/design.md): edge (with edge.contract) <- runtime <-
quantize <- training <- cli. No module imports a package above its own, not even inside a
function, so the on-device path (edge, runtime) can ship without the export side."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LEVEL = {"edge": 0, "runtime": 1, "quantize": 2, "training": 3, "cli": 4}


def imported_packages(path: Path) -> set[str]:
    """Top-level project packages a module imports (absolute imports, anywhere in it)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out |= {n.split(".")[0] for n in names} & set(LEVEL)
    return out


def test_no_package_imports_one_above_it():
    upward = []
    for pkg, level in LEVEL.items():
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for dep in imported_packages(path):
                if LEVEL[dep] > level:
                    upward.append(f"{path.relative_to(ROOT)} imports {dep}")
    assert not upward, "imports against the package graph:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from quantize.pipeline import build_bundle\n")
    assert imported_packages(bad) == {"quantize"}
