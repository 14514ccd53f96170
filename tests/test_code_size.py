"""Small parts (issue 10): no class over 200 lines and no function over 60 in the
packages (bench/ is exempt: benchmarks are scripts). A long one is a sign that two jobs
share it; split it, or name it in ALLOWED with the reason."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("edge", "runtime", "quantize", "training", "cli")
MAX_CLASS, MAX_FUNCTION = 200, 60
ALLOWED: dict[str, str] = {}        # "path:name" -> why it must stay long


def too_long(path: Path, root: Path = ROOT) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        limit = MAX_CLASS if isinstance(node, ast.ClassDef) else \
            MAX_FUNCTION if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) else None
        n = 0 if limit is None else node.end_lineno - node.lineno + 1
        key = f"{path.relative_to(root)}:{getattr(node, 'name', '')}"
        if limit is not None and n > limit and key not in ALLOWED:
            out.append(f"{key} ({n} lines, limit {limit})")
    return out


def test_no_long_classes_or_functions():
    found = [x for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py")) for x in too_long(p)]
    assert not found, "\n".join(found)


def test_the_check_sees_a_long_function(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n" + "    x = 1\n" * 61)
    assert too_long(bad, tmp_path) == ["m.py:f (62 lines, limit 60)"]


def test_commands_define_no_classes_but_argument_types():
    """Issue "a house a newcomer can live in": the commands parse, call the library and
    print; classes live below them. Only cli/args.py holds a class: the one-line parser."""
    found = [f"{p.relative_to(ROOT)}:{n.name}" for p in sorted((ROOT / "cli").glob("*.py"))
             if p.name != "args.py"
             for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.ClassDef)]
    assert not found, "\n".join(found)


def test_commands_are_thin():
    """Issue "a house a newcomer can live in": a command parses its arguments, calls one
    library function and prints the result; no cli/ module over 150 lines."""
    found = [f"{p.relative_to(ROOT)} ({n} lines)" for p in sorted((ROOT / "cli").glob("*.py"))
             if (n := len(p.read_text().splitlines())) > 150]
    assert not found, "\n".join(found)
