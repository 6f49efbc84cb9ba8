"""``dat-mesh scenarios`` lists the shipped scenarios; every command takes one by name."""

from __future__ import annotations

import json

from dat_mesh.cli.main import main
from dat_mesh.spec import catalog


def _described() -> dict[str, str]:
    from dat_mesh.spec.scenario import load_scenario

    return {e.short: load_scenario(e.path).description for e in catalog.shipped()}


def test_scenarios_lists_each_on_one_line(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    entries = catalog.shipped()
    listed = lines[:len(entries)]
    full = _described()
    for e, line in zip(entries, listed, strict=True):
        assert line.split()[0] == e.short and line.endswith(full[e.short])
        if e.short != e.stem:
            assert line.split()[1] == e.stem
    fig4 = next(x for x in listed if x.startswith("fig4 "))
    assert "lock-step" in fig4 and "AD-DAT tracks the centroid" in fig4
    assert "dat-mesh simulate fig4" in " ".join(lines[len(entries):])


def test_scenarios_fit_an_80_column_terminal_cut_between_words(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert max(len(x) for x in lines) <= 80
    entries = catalog.shipped()
    full = _described()
    for e, line in zip(entries, lines[:len(entries)], strict=True):
        desc = full[e.short]
        assert line.split()[0] == e.short
        shown = line[line.index(desc[:12]):]
        assert shown == desc or (shown.endswith("\u2026") and desc.startswith(shown[:-1])
                                 and desc[len(shown) - 1] in " ,;:"), (e.short, shown)
    assert "dat-mesh simulate fig4" in " ".join(lines[len(entries):])


def test_scenarios_json_names_paths_that_load(capsys):
    assert main(["scenarios", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == [e.short for e in catalog.shipped()]
    assert all(r["description"] for r in rows)


def test_commands_take_a_name(capsys, tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "fig4", "--duration", "0.5", "--out", str(out), "--quiet",
                 "--no-report", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "fig4_ad_dat"
    assert main(["gains", "fig8", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "fig8_aa_dat"
    assert main(["creds", "fig4", "--run-id", "byname", "--out", str(tmp_path / "creds")]) == 0
    assert "wrote 10 identities for run byname" in capsys.readouterr().out


def test_a_bad_name_is_one_line(capsys):
    assert main(["run", "fig6", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dat-mesh run: error: scenario = 'fig6': names 3")
