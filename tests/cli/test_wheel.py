"""The wheel carries what a user installs: the CLI, the processes and the paper's scenarios.

Built from this tree with pip, installed into a fresh virtual environment outside the
repository and run there: ``dat-mesh simulate fig4`` and a networked ``dat-mesh run fig4``
by name. The fresh environment takes the wheel with ``--no-deps --no-index`` and borrows the
dependencies (zenoh, numpy, numba, ...) from this interpreter's site-packages through a
``.pth`` line, so that the test costs seconds, not a download of every dependency: a
plain path line in a ``.pth`` file is no site directory, so the editable install's finder
there stays off and ``dat_mesh`` is the wheel's (checked). The dependencies the wheel
declares are checked against pyproject.toml instead.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

from tests.conftest import ROOT, SCENARIOS


def _packages_on_disk() -> set[str]:
    out = set()
    for pkg in ("dat_mesh", "agents", "injector"):
        for init in (ROOT / pkg).rglob("__init__.py"):
            out.add(".".join(init.parent.relative_to(ROOT).parts))
    return out


def test_pyproject_lists_every_package_and_maps_the_scenarios():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    st = meta["tool"]["setuptools"]
    assert set(st["packages"]) == _packages_on_disk() | {"dat_mesh.scenarios"}
    assert st["package-dir"] == {"dat_mesh.scenarios": "scenarios"}
    assert st["package-data"]["dat_mesh.scenarios"] == ["*.toml"]
    assert not (ROOT / "dat_mesh" / "scenarios").exists(), "one copy: scenarios/ only"


def build_wheel(dest: Path) -> Path:
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q",
                        "-w", str(dest)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = dest.glob("dat_mesh-*.whl")
    return whl


def fresh_venv(where: Path, wheel: Path) -> Path:
    """A new environment holding the wheel, the dependencies borrowed; returns its python."""
    venv.EnvBuilder(with_pip=True).create(where)
    py = where / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q",
                        str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], capture_output=True, text=True,
                               check=True).stdout.strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "borrowed_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    return py


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_wheel_runs_shipped_scenarios_by_name_outside_the_repository(tmp_path, watch):
    wheel = build_wheel(tmp_path / "dist")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"dat_mesh/scenarios/{p.name}" for p in SCENARIOS.glob("*.toml")} <= names
    assert {"agents/__main__.py", "injector/__main__.py", "dat_mesh/cli/__main__.py"} <= names
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA")))
    declared = {re.split(r"[<>=!; ]", line.split(": ", 1)[1])[0]
                for line in metadata.decode().splitlines()
                if line.startswith("Requires-Dist:") and "extra ==" not in line}
    wanted = {re.split(r"[<>=!; ]", d)[0] for d in
              tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]}
    assert declared == wanted

    py = fresh_venv(tmp_path / "venv", wheel)
    home = tmp_path / "elsewhere"  # no scenarios/, no source tree
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(py), "-c", "import dat_mesh, dat_mesh.spec.catalog as c; "
                            "print(dat_mesh.__file__); print(c.shipped_dir())"],
                           capture_output=True, text=True, cwd=home, env=env, timeout=60)
    pkg, shipped = where.stdout.split()
    venv_root = str(tmp_path / "venv")
    assert pkg.startswith(venv_root) and shipped.startswith(venv_root), where.stdout
    cli = tmp_path / "venv" / "bin" / "dat-mesh"

    def dat_mesh(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
        r = subprocess.run([str(cli), *args], capture_output=True, text=True, cwd=home, env=env,
                           timeout=timeout)
        watch.scan()
        return r

    r = dat_mesh("scenarios")
    assert r.returncode == 0 and r.stdout.startswith("fig3 "), r.stdout + r.stderr
    r = dat_mesh("simulate", "fig4", "--duration", "1", "--out", "sim", "--quiet", "--no-report")
    assert r.returncode == 0, r.stderr
    sim = json.loads((home / "sim" / "summary.json").read_text())
    assert sim["scenario"] == "fig4_ad_dat" and sim["rounds"] == 1000
    r = dat_mesh("run", "fig4", "--duration", "1", "--out", "net", "--quiet", "--no-report")
    assert r.returncode == 0, r.stderr[-3000:]
    net = json.loads((home / "net" / "summary.json").read_text())
    assert net["mode"] == "run" and net["rounds"] == 1000 and not net["interrupted"]
    assert net["security"]["mode"] == "mtls-acl"
    assert net["simulator"]["max_abs_diff_x"] <= 1e-9, net["simulator"]
    assert net["tail_max_error"] == pytest.approx(sim["tail_max_error"], abs=1e-9)
