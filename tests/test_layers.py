"""The architecture as the README draws it: dependencies point one way (bullettime, service -> worker ->
nsff_core) and no modules import each other in a loop. Read from the sources (every import, lazy ones too)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bullettime", "service", "worker", "nsff_core")
# what each package may import of the others
ALLOWED = {"bullettime": {"service", "worker", "nsff_core"}, "service": {"worker", "nsff_core"},
           "worker": {"nsff_core"}, "nsff_core": set()}


def _imports() -> dict[str, set[str]]:
    """module -> the project's modules it imports."""
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
             for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            found |= {n for n in names if n in files and n != mod}
        graph[mod] = found
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_loop():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_back_through_others():
    graph = _imports()
    assert len(graph) > 50 and graph["service.scenes"]  # the sources were read
    assert _cycles(graph) == []


def test_dependencies_point_one_way():
    wrong = sorted((mod, dep) for mod, deps in _imports().items() for dep in deps
                   if dep.split(".")[0] != mod.split(".")[0] and dep.split(".")[0] not in ALLOWED[mod.split(".")[0]])
    assert wrong == []


def test_the_api_runs_on_its_own_install():
    """The API's image installs the base dependencies only (no torch, no OpenCV: docker/Dockerfile.api): the
    command line's parser, the app and what its routes call must import without them (the CLI's synthetic
    defaults once pulled OpenCV into `bullettime serve` and the API image did not start)."""
    code = ("import sys\n"
            "for m in ('torch', 'cv2', 'scipy', 'pycolmap', 'transformers', 'PIL'): sys.modules[m] = None\n"
            "import bullettime.cli, bullettime.serve, service.app\n"
            "bullettime.cli.build_parser()\n"
            "import nsff_core.camera_paths, nsff_core.shots\n"  # the preset paths the API builds itself
            "service.app.create_app\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_no_unused_imports_or_undefined_names():
    """pyflakes over the project's code: an import left behind, a name used but never defined."""
    found = subprocess.run([sys.executable, "-m", "pyflakes", *PACKAGES, "bench", "docker", "tests"], cwd=ROOT,
                           capture_output=True, text=True)
    assert found.returncode == 0 and not found.stdout, found.stdout + found.stderr
