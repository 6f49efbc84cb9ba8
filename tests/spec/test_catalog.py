"""Scenarios by name: the shipped ones resolve by file stem or by a short, unambiguous prefix;
a path is a path; a name that is neither says what exists."""

from __future__ import annotations

import pytest

from dat_mesh.errors import ScenarioError
from dat_mesh.spec import catalog
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import SCENARIOS


def test_the_shipped_scenarios_are_the_repositorys_folder():
    # a source tree (and an editable install) reads scenarios/ itself: one copy, no drift
    assert catalog.shipped_dir() == SCENARIOS
    assert set(catalog.stems()) == {p.stem for p in SCENARIOS.glob("*.toml")}
    assert catalog.stems()[:3] == ["fig3_dat_disturbed", "fig4_ad_dat", "fig6_crash_rt"]


@pytest.mark.parametrize("name, stem", [
    ("fig4", "fig4_ad_dat"), ("fig4_ad_dat", "fig4_ad_dat"), ("fig11", "fig11_formation_ad_dat"),
    ("fig6_leave_rejoin", "fig6_leave_rejoin"), ("fig6_crash", "fig6_crash_rt"),
    ("partition", "partition_drill"),
])
def test_names_resolve_to_shipped_files(name, stem):
    assert catalog.resolve(name) == SCENARIOS / f"{stem}.toml"
    assert load_scenario(name).name == stem


def test_every_short_name_listed_resolves_to_its_own_scenario():
    entries = catalog.shipped()
    assert {e.short for e in entries} >= {"fig3", "fig4", "fig7", "fig8", "fig11", "fig13"}
    for e in entries:
        assert catalog.resolve(e.short) == e.path
        assert load_scenario(e.short).name == e.stem  # every shipped file names itself


def test_an_ambiguous_prefix_lists_what_it_names():
    with pytest.raises(ScenarioError) as ei:
        catalog.resolve("fig6")
    msg = str(ei.value)
    assert "names 3 shipped scenarios" in msg
    assert "fig6_crash_rt, fig6_leave_rejoin, fig6_leave_rt" in msg


def test_an_unknown_name_lists_the_known_ones():
    with pytest.raises(ScenarioError) as ei:
        catalog.resolve("fig9")
    msg = str(ei.value)
    assert "scenario = 'fig9': no such file or shipped scenario" in msg
    assert "fig3, fig4," in msg and "`dat-mesh scenarios` lists them" in msg


def test_a_path_is_a_path(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text((SCENARIOS / "fig4_ad_dat.toml").read_text().replace('"fig4_ad_dat"', '"mine"'))
    assert load_scenario(f).name == "mine" and load_scenario(str(f)).name == "mine"
    # a missing path is not looked up by name, but the error points at the name
    with pytest.raises(ScenarioError) as ei:
        catalog.resolve(tmp_path / "fig4_ad_dat.toml")
    assert "no such file" in str(ei.value) and "shipped scenario of that name: fig4_ad_dat" in str(ei.value)
    # a file in the working directory wins over a shipped name
    (tmp_path / "fig4").write_text(f.read_text())
    assert catalog.resolve(tmp_path / "fig4") == tmp_path / "fig4"
