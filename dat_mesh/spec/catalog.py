"""The scenarios that ship with dat-mesh, by name: ``fig4``, ``fig4_ad_dat`` or a path.

The repository keeps one copy of the paper's scenarios, in its top-level ``scenarios/``
folder (TOML files a user browses and edits). The wheel maps that folder into the package as
``dat_mesh/scenarios/`` (``[tool.setuptools.package-dir]`` in pyproject.toml), so an
installed dat-mesh carries them too; a source tree or an editable install reads the folder
itself. Nothing is copied by hand, so the two cannot drift.

A name is a shipped scenario's file stem (``fig6_leave_rejoin``) or a prefix of one that ends
at an underscore and names no other (``fig4``, ``fig6_crash``); ``fig6`` names three and is
refused with the three listed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from dat_mesh.errors import ScenarioError

SUFFIX = ".toml"


def shipped_dir() -> Path | None:
    """The folder of the shipped scenarios: the package's own (an installed wheel), else the
    source tree's ``scenarios/`` beside the package (a checkout or an editable install)."""
    package = Path(__file__).resolve().parents[1]  # dat_mesh/
    installed = package / "scenarios"
    if installed.is_dir():
        return installed
    tree = package.parent
    if (tree / "pyproject.toml").is_file() and (tree / "scenarios").is_dir():
        return tree / "scenarios"
    return None


def _natural(stem: str) -> tuple:
    """``fig3`` < ``fig4`` < ``fig11``: the figures in the paper's order, the drills after."""
    parts = re.split(r"(\d+)", stem)
    return (not stem.startswith("fig"), [int(p) if p.isdigit() else p for p in parts])


@dataclass(frozen=True)
class Entry:
    """One shipped scenario: its file, its stem and the shortest name that resolves to it."""

    path: Path
    short: str

    @property
    def stem(self) -> str:
        return self.path.stem


def stems() -> list[str]:
    """The shipped scenarios' stems, figures first in the paper's order."""
    d = shipped_dir()
    if d is None:
        return []
    return sorted((p.stem for p in d.glob(f"*{SUFFIX}")), key=_natural)


def _prefixes(stem: str) -> list[str]:
    """``fig6_leave_rejoin`` -> ``["fig6", "fig6_leave", "fig6_leave_rejoin"]``."""
    parts = stem.split("_")
    return ["_".join(parts[:k]) for k in range(1, len(parts) + 1)]


def shipped() -> list[Entry]:
    """Every shipped scenario with its short name (the shortest unambiguous prefix)."""
    d = shipped_dir()
    names = stems()
    out = []
    for stem in names:
        short = next(p for p in _prefixes(stem) if p == stem or matches(p, names) == [stem])
        out.append(Entry(d / f"{stem}{SUFFIX}", short))  # type: ignore[operator]
    return out


def matches(name: str, names: list[str]) -> list[str]:
    """The stems ``name`` resolves to: itself, or those it is an underscore-prefix of."""
    if name in names:
        return [name]
    return [s for s in names if s.startswith(f"{name}_")]


def resolve(name_or_path: str | Path) -> Path:
    """The file of a scenario given by path or by name (see the module's docstring).

    An existing file is taken as it is; something that looks like a path (a separator or a
    ``.toml`` suffix) must exist; anything else is looked up among the shipped scenarios.
    Raises :class:`ScenarioError` naming what was asked and what exists."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    text = str(name_or_path)
    names = stems()
    if "/" in text or text.endswith(SUFFIX) or p.is_dir():
        hint = ""
        if p.stem in names:
            hint = f", or the shipped scenario of that name: {p.stem}"
        raise ScenarioError("scenario", text, f"a readable TOML file{hint}",
                            problem="no such file" if not p.exists() else "not a file")
    found = matches(text, names)
    if len(found) == 1:
        return shipped_dir() / f"{found[0]}{SUFFIX}"  # type: ignore[operator]
    if found:
        raise ScenarioError("scenario", text, f"one of {', '.join(found)}",
                            problem=f"names {len(found)} shipped scenarios")
    known = ", ".join(e.short for e in shipped()) or "none are installed"
    raise ScenarioError("scenario", text,
                        f"a TOML file or the name of a shipped scenario ({known}; "
                        "`dat-mesh scenarios` lists them)",
                        problem="no such file or shipped scenario")
