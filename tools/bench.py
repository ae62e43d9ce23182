"""``hexapod bench NAME [args]``: run ``benchmarks/bench_NAME.py`` with its own arguments.

Benchmarks are the scripts of ``benchmarks/``, installed with the package (as package
data beside ``common/``: :func:`common.paths.benchmarks_dir`). They run in this process
through :mod:`runpy`, with the folder holding the packages on ``sys.path``. Those that
drive the system through the test harness (``tests/procs.py``, ``tests/netns.py``) need
a checkout, which has ``tests/``; an installed package lists them as such.
"""

from __future__ import annotations

import ast
import runpy
import sys
from pathlib import Path

from common.paths import benchmarks_dir, package_root

ROOT = package_root()
BENCH_DIR = benchmarks_dir()
PREFIX = "bench_"
HARNESS = "tests"  # the package of the test helpers some benchmarks drive the system with


def available() -> dict[str, Path]:
    """Benchmark name → script, for every ``benchmarks/bench_*.py``."""
    if not BENCH_DIR.is_dir():
        return {}
    return {p.stem[len(PREFIX):]: p for p in sorted(BENCH_DIR.glob(f"{PREFIX}*.py"))}


def _parse(path: Path) -> ast.Module | None:
    try:
        return ast.parse(path.read_text(encoding="utf-8"))
    except (OSError, SyntaxError, ValueError):
        return None


def _first_doc_line(path: Path) -> str:
    """The first line of a script's docstring, read without running the script."""
    tree = _parse(path)
    if tree is None:
        return "(unreadable)"
    doc = ast.get_docstring(tree)
    return doc.strip().split("\n", 1)[0].rstrip(".") if doc else ""


def needs_harness(path: Path) -> bool:
    """Whether the script imports the test helpers (``tests.*``), read without running it."""
    tree = _parse(path)
    if tree is None:
        return False
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            names = [node.module] if node.module and node.level == 0 else []
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        if any(n.split(".")[0] == HARNESS for n in names):
            return True
    return False


def harness_available() -> bool:
    """The test helpers are beside the code (a checkout; :func:`main` puts its root on
    ``sys.path``), not some other ``tests`` package that happens to be importable."""
    return (ROOT / HARNESS / "__init__.py").is_file()


def listing() -> str:
    benches = available()
    if not benches:
        return f"no benchmarks found in {BENCH_DIR}"
    width = max(len(n) for n in benches)
    harness = harness_available()
    lines = ["usage: hexapod bench NAME [args]   (hexapod bench NAME --help for its options)",
             "", "available benchmarks:"]
    for name, path in benches.items():
        note = "" if harness or not needs_harness(path) else "  [needs a checkout: tests/]"
        lines.append(f"  {name:<{width}}  {_first_doc_line(path)}{note}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help", "list"):
        print(listing())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    path = available().get(name)
    if path is None:
        print(f"hexapod bench: unknown benchmark {name!r}\n\n{listing()}", file=sys.stderr)
        return 2
    if needs_harness(path) and not harness_available():
        print(f"hexapod bench {name}: this benchmark drives the system through the test "
              f"helpers (tests/), which only a checkout has: run it from a clone of the "
              f"repository", file=sys.stderr)
        return 2
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    saved_argv = sys.argv
    sys.argv = [str(path), *rest]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:  # the script's own exit status
        code = exc.code
        if code is None:
            return 0
        if isinstance(code, int):
            return code
        print(code, file=sys.stderr)
        return 1
    finally:
        sys.argv = saved_argv
    return 0


if __name__ == "__main__":
    sys.exit(main())
