"""The package graph is a DAG (docs/design.md): edge (with edge.contract) <- runtime,
edge <- world (the synthetic world, beside the car's code), then quantize <- training <-
cli over both. No module imports a package it may not, not even inside a function, so the
on-device path (edge, runtime) ships without the world and the export side."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"edge": set(), "runtime": {"edge"}, "world": {"edge"},
           "quantize": {"edge", "runtime", "world"},
           "training": {"edge", "runtime", "world", "quantize"},
           "cli": {"edge", "runtime", "world", "quantize", "training"}}
LEVEL = ALLOWED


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
    for pkg, allowed in ALLOWED.items():
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for dep in imported_packages(path) - {pkg}:
                if dep not in allowed:
                    upward.append(f"{path.relative_to(ROOT)} imports {dep}")
    assert not upward, "imports against the package graph:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from quantize.pipeline import build_bundle\n")
    assert imported_packages(bad) == {"quantize"}
