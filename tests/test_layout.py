"""The code's shape (README "Layout"): imports flow one way, no import cycle, short functions, a
thin command line, no probing of datasets or front ends in the pipeline."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "workbench"
ENTRY_POINTS = {
    "workbench.process",
    "workbench.batch.__main__",
    "workbench.generate",
    "workbench.train",
    "workbench.evaluate",
}  # failures and compare are libraries with a main
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, ast.Module]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        out[name] = ast.parse(p.read_text(), str(p))
    return out


def _imports(tree: ast.Module, known: set[str], top_level_only: bool) -> set[str]:
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for n in nodes:
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("workbench"):
            out |= {n.module} | {f"{n.module}.{a.name}" for a in n.names}
        elif isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
    return out & known


def test_no_import_cycle_among_module_level_imports():
    mods = _modules()
    graph = {m: _imports(t, set(mods), top_level_only=True) - {m} for m, t in mods.items()}
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            assert state.get(n) != 1, f"import cycle: {' -> '.join(path[path.index(n) :] + [n]) if n in path else m + ' -> ' + n}"
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_library_never_imports_an_entry_point():
    mods = _modules()
    for m, tree in mods.items():
        if m in ENTRY_POINTS:
            continue
        bad = _imports(tree, set(mods), top_level_only=False) & ENTRY_POINTS
        assert not bad, f"{m} imports the entry point(s) {sorted(bad)}: the command line sits on top of the library"


def test_no_function_is_longer_than_80_lines_and_process_main_is_thin():
    long = []
    for m, tree in _modules().items():
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES:
                long.append(f"{m}.{n.name}: {n.end_lineno - n.lineno + 1} lines")
    assert not long, long
    main = next(n for n in _modules()["workbench.process"].body if isinstance(n, ast.FunctionDef) and n.name == "main")
    assert main.end_lineno - main.lineno + 1 <= 40


def test_the_pipeline_reads_datasets_and_front_ends_through_their_protocols():
    tree = _modules()["workbench.pipeline"]
    probes = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in ("getattr", "hasattr")]
    assert not probes, [ast.unparse(p) for p in probes]


def test_help_imports_no_solver_network_or_point_cloud_library():
    """`python -m workbench.process --help` lists every option and plug-in without importing gtsam,
    torch or open3d (it imported gtsam through the back ends' registry)."""
    import subprocess
    import sys

    code = (
        "import contextlib, io, sys\nfrom workbench.process import main\nout = io.StringIO()\n"
        "with contextlib.redirect_stdout(out):\n    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
        "assert '--observation-noise' in out.getvalue() and 'max-mixture' in out.getvalue()\n"
        "print(sorted(m for m in ('gtsam', 'torch', 'open3d', 'torchvision') if m in sys.modules))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().splitlines()[-1] == "[]", p.stdout
