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

ORDER = ("base", "core", "net", "results", "runtime", "tools")  # lowest first

# module (or package: its submodules too) -> layer
LAYERS = {
    # base: imported by every layer, importing none
    "dat_mesh": "base",  # the package itself (its version), not its modules
    "dat_mesh.errors": "base",
    "dat_mesh.console": "base",  # the terminal, a leaf
    # core: the mathematics and the decisions, no I/O
    "dat_mesh.graph": "core",
    "dat_mesh.signals": "core",
    "dat_mesh.kernels": "core",
    "dat_mesh.laws": "core",
    "dat_mesh.injection": "core",
    "dat_mesh.membership": "core",
    "dat_mesh.scenario": "core",
    "dat_mesh.gains": "core",
    "dat_mesh.metrics": "core",
    "dat_mesh.checks": "core",
    "dat_mesh.keys": "core",
    "dat_mesh.auth": "core",  # seal and open are pure functions of bytes and keys
    "dat_mesh.wire": "core",
    "dat_mesh.simulator": "core",
    "dat_mesh.core": "core",
    "dat_mesh.core.realtime": "core",
    "dat_mesh.simworld": "core",
    "dat_mesh.chaos": "core",
    # net: sessions, configuration, identities and keys
    "dat_mesh.transport": "net",
    "dat_mesh.zconf": "net",
    "dat_mesh.security": "net",
    "dat_mesh.meta": "net",
    "dat_mesh.netns": "net",
    # results: a run directory in, summaries, figures and tables out
    "dat_mesh.output": "results",
    "dat_mesh.runs": "results",
    "dat_mesh.derived": "results",
    "dat_mesh.recorder": "results",  # the run's recording: written by the runtime, read here
    "dat_mesh.results": "results",
    "dat_mesh.report": "results",
    "dat_mesh.compare": "results",
    "dat_mesh.tables": "results",
    "dat_mesh.gain_report": "results",
    # runtime: the processes and what drives them
    "agents": "runtime",
    "injector": "runtime",
    "dat_mesh.supervisor": "runtime",
    "dat_mesh.procs": "runtime",
    "dat_mesh.forkserver": "runtime",
    "dat_mesh.live": "runtime",
    "dat_mesh.rogue": "runtime",
    "dat_mesh.adhoc": "runtime",
    # tools: the command line, drills and benchmarks
    "dat_mesh.cli": "tools",
    "dat_mesh.bench": "tools",
    "dat_mesh.netbench": "tools",
    "dat_mesh.drill": "tools",
    "dat_mesh.intrude": "tools",
}

# Imports that run back up, known and being removed: (importer, imported). Delete an entry
# with its import (the test fails on an entry that no longer exists). Empty: the last one,
# the report rebuilding a run through a whole Supervisor, went with dat_mesh/results.py.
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


def test_the_check_sees_imports_inside_functions(tmp_path):
    """The parser itself: an import in a function body counts (a check that could not fail
    would prove nothing)."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from dat_mesh import supervisor\n    import agents.agent\n")
    found = imports("dat_mesh.metrics", f, {"dat_mesh.supervisor", "agents.agent"})
    assert found == [("dat_mesh.supervisor", 2), ("agents.agent", 3)]
    assert layer_of("dat_mesh.core.anything_new") == "core"
    assert layer_of("dat_mesh.anything_new") is None  # must be given a layer


def test_agent_and_injector_processes_do_not_load_numba_or_scipy():
    """They run the kernels as plain Python: numba and LLVM would add ~40 MB to each process,
    scipy (the gains' solvers) more."""
    code = ("import sys, agents.__main__, agents.agent, injector.injector; "
            "print(sorted(m for m in ('numba', 'llvmlite', 'scipy', 'agents.host', "
            "'dat_mesh.core.block') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_agent_hosts_are_the_process_that_loads_numba():
    """The one exception, by design: an agent host (agents/host.py, dat_mesh/core/block.py)
    steps its block with the simulator's compiled kernels, so it loads numba (and the scipy
    that numba itself imports when installed). The one-agent path above never imports it."""
    code = ("import sys; from agents.host import Host; from dat_mesh.core.block import BlockCore, "
            "initial_block_state; from dat_mesh.scenario import load_scenario, with_overrides; "
            "import numpy as np; "
            "sc = with_overrides(load_scenario('scenarios/fig4_ad_dat.toml'), "
            "**{'run.hosts': 2, 'run.duration': 0.01}); "
            "BlockCore(sc, 0, sc.host_blocks(), initial_block_state(sc, np.arange(3))); "
            "print('numba' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True"
