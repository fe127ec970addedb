"""The import rules of ARCHITECTURE.md, checked on the source (AST) and in fresh processes.

- the library below the CLI (``shared/pirqa`` but ``cli.py`` and ``commands/``) never names a
  services module, by import or by string;
- a service never imports another service;
- geometry (``pirqa.mcop``, ``pirqa.io``) loads neither torch nor the database or the queue;
  the API, the job params and the patch bank never load torch;
- each worker's entry point registers its own tasks, not the other services';
- the import graph of the library and the services has no cycle, counting imports inside
  functions and ``importlib.import_module`` calls.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LIBRARY = REPO / "shared" / "pirqa"
SERVICES = REPO / "services"
ENTRY_POINTS = {"projector": "pirqa.projection.project", "inferencer": "pirqa.inference.complete",
                "trainer": "pirqa.training.train"}


def _module_name(path: Path, roots: tuple[Path, ...] = ()) -> str:
    """The dotted name of ``path``: under ``shared/`` for the library, else under the repo
    (or under the first of ``roots`` holding it)."""
    root = next((r for r in roots if path.is_relative_to(r)), None)
    if root is None:
        root = REPO / "shared" if path.is_relative_to(LIBRARY) else REPO
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "migrations" not in p.parts)


def _dynamic_import(node: ast.Call, modules: set[str] | frozenset[str]) -> list[str]:
    """What ``importlib.import_module(...)`` / ``__import__(...)`` may load: the named module,
    or for an f-string every module under its constant prefix."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name not in {"import_module", "__import__"} or not node.args:
        return []
    arg = node.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return [arg.value]
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        prefix = str(arg.values[0].value)
        return sorted(m for m in modules if m.startswith(prefix))
    return []


def _imports(path: Path, *, modules: set[str] | frozenset[str] = frozenset(),
             top_level: bool = False, roots: tuple[Path, ...] = ()) -> list[tuple[int, str]]:
    """(line, module) of each import in ``path``; relative imports resolved; imports inside
    functions too unless ``top_level``, and ``importlib.import_module`` calls. ``from a import
    b`` is an import of ``a.b`` where that is one of ``modules``, else of ``a`` and ``a.b``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path, roots).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: list[tuple[int, str]] = []
    for node in (tree.body if top_level else ast.walk(tree)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            subs = [f"{base}.{a.name}" for a in node.names]
            if not all(sub in modules for sub in subs):
                found.append((node.lineno, base))
            # "from pirqa.queue import reconciler" imports a submodule
            found += [(node.lineno, sub) for sub in subs]
        elif isinstance(node, ast.Call):
            found += [(node.lineno, m) for m in _dynamic_import(node, modules)]
    return found


def _library_below_the_cli() -> list[Path]:
    return [p for p in _sources(LIBRARY)
            if p.name != "cli.py" and "commands" not in p.relative_to(LIBRARY).parts]


def test_the_library_below_the_cli_names_no_services_module() -> None:
    offences = []
    for path in _library_below_the_cli():
        for line, name in _imports(path):
            if name == "services" or name.startswith("services."):
                offences.append(f"{path.relative_to(REPO)}:{line} imports {name}")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and node.value.startswith("services."):
                offences.append(f"{path.relative_to(REPO)}:{node.lineno} names "
                                f"{node.value!r}")
    assert offences == []


def test_no_service_imports_another() -> None:
    offences = []
    for service in sorted(p for p in SERVICES.iterdir() if (p / "__init__.py").exists()):
        for path in _sources(service):
            for line, name in _imports(path):
                parts = name.split(".")
                if parts[0] == "services" and len(parts) > 1 and parts[1] != service.name:
                    offences.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    assert offences == []


def _cycles(graph: dict[str, list[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[set[str]] = []

    def visit(m: str) -> None:
        index[m] = low[m] = len(index)
        stack.append(m)
        for n in graph[m]:
            if n not in index:
                visit(n)
                low[m] = min(low[m], low[n])
            elif n in stack:
                low[m] = min(low[m], index[n])
        if low[m] == index[m]:
            component = set()
            while True:
                n = stack.pop()
                component.add(n)
                if n == m:
                    break
            if len(component) > 1:
                cycles.append(component)

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for m in sorted(graph):
        if m not in index:
            visit(m)
    return cycles


def _import_graph(roots: tuple[Path, ...], *, top_level: bool = False,
                  names: tuple[Path, ...] = ()) -> dict[str, list[str]]:
    """module -> the modules of ``roots`` it imports (anywhere in it unless ``top_level``)."""
    known = {_module_name(p, names): p for root in roots for p in _sources(root)}
    return {m: sorted({n for _, n in _imports(p, modules=set(known), top_level=top_level,
                                              roots=names) if n in known and n != m})
            for m, p in known.items()}


def test_the_import_graph_has_no_cycle() -> None:
    """No cycle in the import graph of the library and the services, counting imports
    inside functions (a late import that closes a cycle is still a cycle) and
    ``importlib.import_module`` calls; no exceptions."""
    graph = _import_graph((LIBRARY, SERVICES))
    assert len(graph) > 100  # the whole house: every module of shared/pirqa and services
    assert "pirqa.train" in graph["pirqa.evaluation.harness"]
    assert [sorted(c) for c in _cycles(graph)] == []


def test_the_cycle_check_sees_late_and_dynamic_imports(tmp_path: Path) -> None:
    """The graph builder finds a cycle closed by an import inside a function and one closed
    by ``importlib.import_module`` on an f-string, and none in an acyclic package."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    files = {"__init__.py": "", "a.py": "from pkg import b\n",
             "b.py": "def f():\n    from pkg.c import g\n    return g\n",
             "c.py": "from . import a\ndef g():\n    pass\n",
             "d.py": "import importlib\n"
                     "def load(n):\n    return importlib.import_module(f'pkg.plug.{n}')\n",
             "plug/__init__.py": "", "plug/e.py": "import pkg.d\n", "plug/f.py": ""}
    for name, text in files.items():
        (pkg / name).parent.mkdir(exist_ok=True)
        (pkg / name).write_text(text)
    graph = _import_graph((pkg,), names=(tmp_path,))
    assert graph["pkg.b"] == ["pkg.c"]
    assert sorted(map(sorted, _cycles(graph))) == [["pkg.a", "pkg.b", "pkg.c"],
                                                   ["pkg.d", "pkg.plug.e"]]
    assert _cycles(_import_graph((pkg,), names=(tmp_path,), top_level=True)) == []
    (pkg / "c.py").write_text("def g():\n    pass\n")
    (pkg / "plug" / "e.py").write_text("")
    assert _cycles(_import_graph((pkg,), names=(tmp_path,))) == []


def _fresh(code: str) -> dict:
    """Run ``code`` in a new interpreter (nothing imported yet) and return its JSON output."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


_LOADED = ("import json, sys\n{imports}\n"
           "print(json.dumps(sorted({{m.split('.')[0] if not m.startswith('pirqa.') else "
           "'.'.join(m.split('.')[:2]) for m in sys.modules}})))")


@pytest.mark.parametrize(("imports", "forbidden"), [
    ("import pirqa.mcop, pirqa.mcop.preview, pirqa.io",
     {"torch", "pirqa.db", "pirqa.queue", "sqlalchemy", "celery", "services"}),
    ("import services.api.main", {"torch"}),
    ("import pirqa.params", {"torch", "numba", "pirqa.mcop", "pirqa.db", "pirqa.queue"}),
    ("import pirqa.patchbank", {"torch"}),
    ("import pirqa.queue", {"torch", "services"}),
])
def test_what_a_module_loads(imports: str, forbidden: set[str]) -> None:
    loaded = set(_fresh(_LOADED.format(imports=imports)))
    assert loaded & forbidden == set()


def test_the_api_app_does_not_load_torch(tmp_path: Path) -> None:
    code = ("import json, sys\nfrom pirqa.config import Settings\n"
            "from services.api.main import create_app\n"
            f"create_app(Settings.from_env({{}}, data_dir={str(tmp_path)!r}))\n"
            "print(json.dumps('torch' in sys.modules))")
    assert _fresh(code) is False


@pytest.mark.parametrize("service", sorted(ENTRY_POINTS))
def test_each_worker_entry_point_registers_its_own_tasks(service: str, tmp_path: Path) -> None:
    code = ("import json, os, sys\n"
            f"os.environ['PIRQA_DATA_DIR'] = {str(tmp_path)!r}\n"
            f"import services.{service}.worker as w\n"
            "print(json.dumps({'tasks': sorted(w.app.tasks), 'services': sorted("
            "m for m in sys.modules if m.startswith('services.')), "
            "'torch': 'torch' in sys.modules, 'imports': list(w.app.conf.imports), "
            "'broker': w.app.conf.broker_url}))")
    out = _fresh(code)
    assert ENTRY_POINTS[service] in out["tasks"]
    others = {t for s, t in ENTRY_POINTS.items() if s != service}
    assert others.isdisjoint(out["tasks"])
    assert all(m.split(".")[1] == service for m in out["services"])
    assert out["torch"] is False
    assert out["broker"] == "filesystem://"  # configured by the entry point, from settings


def test_importing_the_queue_configures_nothing(tmp_path: Path) -> None:
    code = ("import json\nimport pirqa.queue as q\n"
            "print(json.dumps({'configured': q.app.conf.broker_url is not None, "
            "'folders': __import__('os').path.exists('var/broker')}))")
    env_dir = tmp_path / "cwd"
    env_dir.mkdir()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=env_dir, timeout=120, env={
                             **os.environ, "PYTHONPATH": os.pathsep.join(
                                 [str(REPO / "shared"), str(REPO)])})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"configured": False,
                                                               "folders": False}
