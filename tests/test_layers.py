"""The layers point one way: no module imports a module of a higher layer.

Read with ``ast`` (every import, those inside functions and ``TYPE_CHECKING`` blocks too),
so this test imports nothing of the project and nothing heavy. The layers and the why are
in docs/architecture.md ("Layers").
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("dat_mesh", "agents", "injector")

#: the layers, lowest first; a module may import its own layer or lower ones
ORDER = ("base", "model", "spec", "protocol", "engine", "sim", "net", "results", "procs", "tools")

# package (or module: a package's modules take its layer) -> layer
LAYERS = {
    # base: imported by every layer, importing none
    # the package itself: the Python API's front door (dat_mesh.api, imported on first
    # attribute access, so `import dat_mesh` stays cheap); no module of the project imports it
    "dat_mesh": "tools",
    "dat_mesh.api": "tools",  # the Python API: scenarios, simulate, run (the CLI is over it)
    "dat_mesh.errors": "base",
    "dat_mesh.console": "base",  # the terminal, a leaf
    "dat_mesh.model": "model",  # the mathematics: pure array functions
    "dat_mesh.spec": "spec",  # scenarios, injections, membership, verdicts
    "dat_mesh.protocol": "protocol",  # keys, messages, codec, authentication: bytes only
    "dat_mesh.engine": "engine",  # sans-I/O engines: events in, actions out
    "dat_mesh.sim": "sim",  # the simulator, the simulated world, chaos
    "dat_mesh.net": "net",  # sessions, zenoh configuration, identities, namespaces
    "dat_mesh.results": "results",  # a run directory in, figures and tables out
    "dat_mesh.procs": "procs",  # the processes: drivers, spawning, the fork server
    "dat_mesh.cli": "tools",  # the command line, drills and benchmarks
    "agents": "tools",  # process entry points, like the command line
    "injector": "tools",
}

# Imports that run back up, known and being removed: (importer, imported). Delete an entry
# with its import (the test fails on an entry that no longer exists). Empty: the last one,
# the report rebuilding a run through a whole Supervisor, went with dat_mesh/results/networked.py.
ALLOWED_UPWARD: set[tuple[str, str]] = set()


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def layer_of(mod: str) -> str | None:
    """The module's layer, or its package's (``dat_mesh`` itself names no modules' layer)."""
    if mod == "dat_mesh":
        return LAYERS[mod]
    parts = mod.split(".")
    for k in range(len(parts), 1 if parts[0] == "dat_mesh" else 0, -1):
        layer = LAYERS.get(".".join(parts[:k]))
        if layer is not None:
            return layer
    return None


def imports(mod: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """(imported project module, line) for every import in the file, at any depth."""
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            for a in node.names:  # `from pkg import module` names the module
                out.append((f"{src}.{a.name}" if f"{src}.{a.name}" in known else src,
                            node.lineno))
    return sorted({(m, line) for m, line in out if m.split(".")[0] in PACKAGES},
                  key=lambda ml: (ml[1], ml[0]))


def test_every_module_has_a_layer():
    missing = sorted(m for m in modules() if layer_of(m) is None)
    assert not missing, f"modules without a layer (add them to LAYERS in {__file__}): {missing}"


def test_no_module_imports_a_higher_layer():
    mods = modules()
    rank = {name: i for i, name in enumerate(ORDER)}
    bad, allowed_seen = [], set()
    for mod, path in mods.items():
        mine = layer_of(mod)
        for target, line in imports(mod, path, set(mods)):
            theirs = layer_of(target)
            if mine is None or theirs is None or rank[theirs] <= rank[mine]:
                continue
            if (mod, target) in ALLOWED_UPWARD:
                allowed_seen.add((mod, target))
                continue
            bad.append(f"{path.relative_to(ROOT)}:{line}: {mod} ({mine}) imports {target} "
                       f"({theirs})")
    assert not bad, "imports that run up the layers " + " < ".join(ORDER) + ":\n" + "\n".join(bad)
    stale = ALLOWED_UPWARD - allowed_seen
    assert not stale, f"allowed upward imports that no longer exist (delete them): {stale}"


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (at any depth of the file)."""
    mods = modules()
    return {mod: {t for t, _ in imports(mod, path, set(mods)) if t in mods and t != mod}
            for mod, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_cycles():
    """Within a layer too: modules that import each other are one concept split in two (or a
    lower one that should be), and a cycle is where an import order bites."""
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_cycle_check_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_tests_sit_in_folders_by_layer():
    """tests/<folder>/ names a package of the layer it tests (cli for the tools)."""
    folders = {p.name for p in (ROOT / "tests").iterdir()
               if p.is_dir() and not p.name.startswith((".", "_"))}
    packages = {name.split(".")[1] for name in LAYERS if name.count(".") == 1}
    assert folders <= packages, f"test folders that are no package of dat_mesh: {folders - packages}"
    loose = sorted(p.name for p in (ROOT / "tests").glob("test_*.py") if p.name != "test_layers.py")
    assert not loose, f"tests outside the layer folders: {loose}"


def test_the_check_sees_imports_inside_functions(tmp_path):
    """The parser itself: an import in a function body counts (a check that could not fail
    would prove nothing)."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from dat_mesh.procs import supervisor\n    import dat_mesh.procs.agent\n")
    found = imports("dat_mesh.spec.metrics", f, {"dat_mesh.procs.supervisor", "dat_mesh.procs.agent"})
    assert found == [("dat_mesh.procs.supervisor", 2), ("dat_mesh.procs.agent", 3)]
    assert layer_of("dat_mesh.engine.anything_new") == "engine"
    assert layer_of("dat_mesh.anything_new") is None  # must be given a layer


def test_agent_and_injector_processes_do_not_load_numba_or_scipy():
    """They run the kernels as plain Python: numba and LLVM would add ~40 MB to each process,
    scipy (the gains' solvers) more. The package's API is named there but not imported."""
    code = ("import sys, dat_mesh, agents.__main__, dat_mesh.procs.agent, dat_mesh.procs.injector; "
            "assert 'dat_mesh.api' not in sys.modules and 'simulate' in dir(dat_mesh); "
            "print(sorted(m for m in ('numba', 'llvmlite', 'scipy', 'dat_mesh.procs.host', "
            "'dat_mesh.engine.block') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_agent_hosts_are_the_process_that_loads_numba():
    """The one exception, by design: an agent host (dat_mesh/procs/host.py, dat_mesh/engine/block.py)
    steps its block with the simulator's compiled kernels, so it loads numba (and the scipy
    that numba itself imports when installed). The one-agent path above never imports it."""
    code = ("import sys; from dat_mesh.procs.host import Host; from dat_mesh.engine.block import BlockCore, "
            "initial_block_state; from dat_mesh.spec.scenario import load_scenario, with_overrides; "
            "import numpy as np; "
            "sc = with_overrides(load_scenario('scenarios/fig4_ad_dat.toml'), "
            "**{'run.hosts': 2, 'run.duration': 0.01}); "
            "BlockCore(sc, 0, sc.host_blocks(), initial_block_state(sc, np.arange(3))); "
            "print('numba' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True"
