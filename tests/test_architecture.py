"""The layout's rules, enforced: the import contracts of pyproject.toml (import-linter), no import cycle between
any two modules of the project, and no source file over the size a reader takes in at once."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("trisystem", "orchestrator", "robot_agent", "services", "annotation")
MAX_LINES = 510  # "about 500": a module a reader takes in at once


def test_import_contracts_hold() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    done = subprocess.run([str(lint), "--config", str(ROOT / "pyproject.toml"), "--no-cache"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"import contracts broken:\n{done.stdout[-6000:]}\n{done.stderr[-2000:]}"


def _cycle(graph: grimp.ImportGraph) -> list[str] | None:
    """One import cycle among the project's modules, or None (Tarjan's strongly connected components)."""
    modules = sorted(m for m in graph.modules if m.split(".")[0] in PARTS)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    counter = [0]

    def visit(v: str) -> list[str] | None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.find_modules_directly_imported_by(v)):
            if w.split(".")[0] not in PARTS:
                continue
            if w not in index:
                found = visit(w)
                if found:
                    return found
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                return sorted(component)
        return None

    sys.setrecursionlimit(10_000)
    for m in modules:
        if m not in index:
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycle_between_any_two_modules() -> None:
    graph = grimp.build_graph(*PARTS, cache_dir=None)
    cycle = _cycle(graph)
    assert cycle is None, f"these modules import each other in a cycle: {cycle}"


def test_no_source_file_over_the_size_limit() -> None:
    long = {str(p.relative_to(ROOT)): n for part in PARTS for p in (ROOT / part).rglob("*.py")
            if "v1" not in p.relative_to(ROOT).parts and (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these modules (over {MAX_LINES} lines): {long}"


def test_the_orchestrator_process_loads_no_model_or_simulator_library() -> None:
    """What import-linter cannot see (imports made at run time): the orchestrator's modules, loaded as its process
    loads them, bring in no torch, transformers, MuJoCo or PyOpenGL."""
    probe = ("import sys, orchestrator.cli, orchestrator.service, orchestrator.api.routes; "
             "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'transformers', 'mujoco', 'OpenGL', "
             "'robot_agent', 'services', 'annotation'}))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"the orchestrator process imports {done.stdout.strip()}"
