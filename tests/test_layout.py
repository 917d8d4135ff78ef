"""The code's shape (README "Layout"): the folders are layers and imports flow one way (down), no
import cycle even through imports inside functions, short functions and files, thin commands, no
plug-in module in the spec, no probing of datasets or front ends in the pipeline."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "workbench"
ENTRY_POINTS = {
    "workbench.process",
    "workbench.batch.__main__",
    "workbench.generate",
    "workbench.train",
    "workbench.evaluate",
    "workbench.failures",
    "workbench.compare",
}
# bottom to top; a module imports its own layer or those below (frontends read datasets' records and
# the back ends' noise parameters; analysis reads run folders; the run core writes them)
LAYERS = ("core", "datasets backend", "frontends verify", "recording", "analysis", "run", "batch", "commands")
MAX_FUNCTION_LINES = 60
MAX_FILE_LINES = 600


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


def _layer(module: str) -> int:
    parts = module.split(".")
    folder = parts[1] if (PACKAGE / parts[1]).is_dir() else "commands"
    return next(i for i, names in enumerate(LAYERS) if folder in names.split())


def test_no_import_cycle_even_through_imports_inside_functions():
    mods = _modules()
    graph = {m: _imports(t, set(mods), top_level_only=False) - {m} - {"workbench"} for m, t in mods.items()}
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


def test_the_folders_are_layers_and_imports_flow_down():
    mods = _modules()
    up = [f"{m} -> {i}" for m, tree in mods.items() for i in _imports(tree, set(mods), top_level_only=False) - {"workbench"} if _layer(i) > _layer(m)]
    assert not up, up


def test_the_top_level_holds_only_the_commands():
    top = {m for m in _modules() if m.count(".") == 1 and not (PACKAGE / m.split(".")[1]).is_dir()}
    assert top == ENTRY_POINTS - {"workbench.batch.__main__"}, sorted(top ^ ENTRY_POINTS)


def test_the_spec_imports_no_plug_in_module():
    """Only the registries and plain parameter records: which plug-ins exist is theirs to say."""
    allowed = {"workbench.backend", "workbench.backend.params", "workbench.datasets", "workbench.frontends"}
    mods = _modules()
    plug = {m for m in mods if m.split(".")[1:2] and m.split(".")[1] in ("backend", "datasets", "frontends")}
    bad = (_imports(mods["workbench.run.spec"], set(mods), top_level_only=False) & plug) - allowed
    assert not bad, sorted(bad)


def test_no_file_is_longer_than_600_lines():
    long = [f"{p.relative_to(PACKAGE)}: {n}" for p in PACKAGE.rglob("*.py") if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES]
    assert not long, long


def test_no_function_is_longer_than_60_lines_and_process_main_is_thin():
    long = []
    for m, tree in _modules().items():
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES:
                long.append(f"{m}.{n.name}: {n.end_lineno - n.lineno + 1} lines")
    assert not long, long
    main = next(n for n in _modules()["workbench.process"].body if isinstance(n, ast.FunctionDef) and n.name == "main")
    assert main.end_lineno - main.lineno + 1 <= 40


def test_the_pipeline_reads_datasets_and_front_ends_through_their_protocols():
    tree = _modules()["workbench.run.pipeline"]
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


def test_no_class_shares_a_mutable_default_between_its_instances():
    """A dict or list assigned in a class body is one object for every instance (BopDataset's
    `obj_ids = {}` was): state belongs in __init__ or a dataclass field's default_factory."""
    shared = []
    for m, tree in _modules().items():
        for c in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
            for n in c.body:
                v = n.value if isinstance(n, (ast.Assign, ast.AnnAssign)) else None
                mutable = isinstance(v, (ast.Dict, ast.List, ast.Set, ast.DictComp, ast.ListComp, ast.SetComp))
                if mutable or (isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id in ("dict", "list", "set")):
                    shared.append(f"{m}.{c.name}: {ast.unparse(n)[:60]}")
    assert not shared, shared
