"""Reports and comparisons of run directories: every figure kind renders a real, non-blank
PNG, the HTML page links only files that exist, and comparing runs finds zero or non-zero
differences where it should. Runs are short simulations written to tmp dirs."""

from __future__ import annotations

import argparse
import json
import shutil
import struct
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from dat_mesh.cli import compare as compare_cli
from dat_mesh.cli import report as report_cli
from dat_mesh.errors import DatMeshError
from dat_mesh.results.compare import compare_runs
from dat_mesh.results.report import (
    Band,
    decimate,
    envelope,
    injection_bands,
    load_run,
    membership_bands,
    render_report,
)
from dat_mesh.results.runs import simulate_to_dir
from dat_mesh.spec.scenario import load_scenario, with_overrides

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"

# scenario file, overrides, figures expected in report/
CASES: dict[str, tuple[str, dict[str, object], set[str]]] = {
    "fig4": ("fig4_ad_dat.toml", {"run.duration": 3.0},
             {"states", "error", "disturbance"}),
    "fig6": ("fig6_leave_rejoin.toml", {"run.duration": 16.0, "run.dt": 0.005},
             {"states", "error", "disturbance"}),
    "fig8": ("fig8_aa_dat.toml", {"run.duration": 3.0},
             {"states", "error", "disturbance", "estimation"}),
    "fig11": ("fig11_formation_ad_dat.toml", {"run.duration": 3.0},
              {"states", "error", "disturbance", "formation", "formation_error"}),
}


def _simulate(root: Path, name: str, file: str, **overrides: object) -> Path:
    sc = with_overrides(load_scenario(SCENARIOS / file), **overrides)
    out = root / name
    simulate_to_dir(sc, out)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("runs")
    return {k: _simulate(root, k, f, **ov) for k, (f, ov, _) in CASES.items()}


def assert_valid_png(path: Path) -> None:
    """PNG signature, an IHDR with a sane size, and pixels that are not all one colour."""
    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n", f"{path} lacks the PNG signature"
    assert raw[12:16] == b"IHDR", f"{path}: first chunk is {raw[12:16]!r}, expected IHDR"
    w, h = struct.unpack(">II", raw[16:24])
    assert 200 <= w <= 5000 and 200 <= h <= 5000, f"{path}: odd size {w}x{h}"
    img = mpimg.imread(path)
    assert img.shape[:2] == (h, w)
    assert float(img.std()) > 0.0, f"{path} is blank"
    colours = np.unique(img.reshape(-1, img.shape[-1])[::7], axis=0)
    assert len(colours) > 10, f"{path} has only {len(colours)} distinct colours"


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.imgs: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        d = dict(attrs)
        if tag == "img" and d.get("src"):
            self.imgs.append(str(d["src"]))
        if tag == "a" and d.get("href"):
            self.links.append(str(d["href"]))
        # a self-contained page: no external stylesheet or script
        assert not (tag == "link" or (tag == "script" and d.get("src"))), (tag, d)


def assert_page_links_exist(page: Path) -> _Links:
    p = _Links()
    p.feed(page.read_text())
    assert p.imgs, f"{page} has no images"
    for ref in p.links + p.imgs:
        assert "://" not in ref, f"{page} links outside: {ref}"
        assert (page.parent / ref).is_file(), f"{page} links {ref}, which does not exist"
    return p


# ------------------------------------------------------------------------------ report
@pytest.mark.parametrize("case", list(CASES))
def test_report_renders_every_figure_kind(runs: dict[str, Path], case: str) -> None:
    res = render_report(runs[case])
    expected = CASES[case][2]
    assert set(res.figures) == expected, repr(res)
    assert res.out_dir == runs[case] / "report"
    for paths in res.figures.values():
        assert [p.suffix for p in paths] == [".png"]
        assert_valid_png(paths[0])
    links = assert_page_links_exist(res.html)
    assert {Path(i).stem for i in links.imgs} == expected
    assert set(res.files) == {p for ps in res.figures.values() for p in ps} | {res.html}
    text = res.html.read_text()
    assert "Per agent" in text and "Verdict" in text


def test_report_page_has_phases_of_a_leave_and_rejoin(runs: dict[str, Path]) -> None:
    page = render_report(runs["fig6"]).html.read_text()
    assert "<h2>Phases</h2>" in page
    assert "1,2,3,4,5</td>" in page  # the phase with agent 6 away


def test_membership_bands_from_phases_and_from_events(runs: dict[str, Path]) -> None:
    summary = json.loads((runs["fig6"] / "summary.json").read_text())
    assert membership_bands(summary, 16.0) == [Band(6.0, 15.0, "membership", "agent 6 out")]
    events = [{"t": 2.0, "kind": "crash", "agents": [2, 3]},
              {"t": 4.0, "kind": "rejoin", "agents": [2]},
              {"t": 1.0, "kind": "freeze", "agents": 5}]
    bands = membership_bands({"events": events}, 10.0)
    assert bands == [Band(1.0, 10.0, "membership", "agent 5 out (freeze)"),
                     Band(2.0, 4.0, "membership", "agent 2 out (crash)"),
                     Band(2.0, 10.0, "membership", "agent 3 out (crash)")]
    assert membership_bands({}, 10.0) == []


def test_injection_bands_skip_whole_run_injections() -> None:
    inj = [{"kind": "harmonic", "targets": "all", "start": 0.0, "stop": None},
           {"kind": "bias", "targets": [2, 4], "start": 3.0, "stop": 5.0},
           {"kind": "step", "targets": [1], "start": 8.0}]
    bands, whole = injection_bands({"injections": inj}, 0.0, 10.0)
    assert whole == ["harmonic on all"]
    assert bands == [Band(3.0, 5.0, "injection", "bias on 2,4"),
                     Band(8.0, 10.0, "injection", "step on 1")]


def test_report_shades_events_and_injections_from_the_summary(
        runs: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "fig4_with_events"
    shutil.copytree(runs["fig4"], run)
    s = json.loads((run / "summary.json").read_text())
    s["events"] = [{"t": 1.0, "kind": "leave", "agents": [3]},
                   {"t": 2.0, "kind": "rejoin", "agents": [3]}]
    s["injections"] = [{"kind": "bias", "targets": [1], "start": 0.5, "stop": 1.5}]
    (run / "summary.json").write_text(json.dumps(s))
    res = render_report(run, formats=("png", "svg"))
    assert {p.suffix for ps in res.figures.values() for p in ps} == {".png", ".svg"}
    assert_valid_png(res.figures["states"][0])
    page = res.html.read_text()
    assert "<h2>Events</h2>" in page and "<h2>Injections</h2>" in page
    assert_page_links_exist(res.html)


def test_report_of_a_sparse_hand_written_run(tmp_path: Path) -> None:
    """A networked run may miss rows and leave cells empty; the summary may be minimal."""
    run = tmp_path / "sparse"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"scenario": "hand"}))
    rows = ["round,t,agent,live,x_0,target_0,err"]
    for k in range(40):
        for a in (1, 2):
            if (k, a) == (7, 2):
                continue  # a lost row
            x = np.sin(0.1 * k) + 0.5 * a * np.exp(-0.1 * k)
            err = "" if k == 3 else f"{abs(x - np.sin(0.1 * k))}"  # an empty cell
            rows.append(f"{k},{0.1 * k},{a},1,{x},{np.sin(0.1 * k)},{err}")
    (run / "trajectory.csv").write_text("\n".join(rows) + "\n")
    r = load_run(run)
    assert r.cols["x_0"].shape == (40, 2) and not r.present[7, 1] and r.n_rows == 79
    assert np.isnan(r.cols["err"][3]).all()
    res = render_report(run)
    assert set(res.figures) == {"states", "error"}
    for ps in res.figures.values():
        assert_valid_png(ps[0])
    assert_page_links_exist(res.html)


def test_report_errors_name_the_problem(tmp_path: Path, runs: dict[str, Path]) -> None:
    with pytest.raises(DatMeshError, match="does not exist"):
        render_report(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatMeshError, match="no summary.json"):
        render_report(tmp_path / "empty")
    with pytest.raises(DatMeshError, match=r"'gif'.*expected one or more of"):
        render_report(runs["fig4"], formats=("gif",))


def test_decimate_keeps_extremes_and_bounds_points() -> None:
    t = np.linspace(0.0, 30.0, 180_001)
    y = np.sin(t)
    y[12_345] = 50.0
    y[100_000:100_010] = np.nan
    td, yd = decimate(t, y, 5000)
    assert td.size <= 5000 and np.all(np.diff(td) >= 0)
    assert np.nanmax(yd) == 50.0 and np.nanmin(yd) == pytest.approx(-1.0, abs=1e-6)
    te, ye, bucket = envelope(t, np.abs(y), 1000)
    assert te.size <= 1000 and bucket > 1 and np.nanmax(ye) == 50.0
    ts, ys = decimate(t[:100], y[:100], 5000)
    assert ts.size == 100


# ------------------------------------------------------------------------------ compare
def test_compare_with_itself_is_zero(runs: dict[str, Path], tmp_path: Path) -> None:
    res = compare_runs(runs["fig8"], runs["fig8"], out_dir=tmp_path / "cmp")
    assert res["aligned_by"] == "round" and res["rows"] == 6 * 3000
    assert set(res["families"]) >= {"x", "z", "deltahat", "xhat"}
    assert all(v == 0.0 for v in res["max_abs_diff"].values()), res["max_abs_diff"]
    assert res["families"]["x"]["at"] is None
    assert_valid_png(Path(res["figures"][0]))


def test_compare_with_another_seed_differs(runs: dict[str, Path], tmp_path: Path) -> None:
    other = _simulate(tmp_path, "fig4_seed2", "fig4_ad_dat.toml",
                      **{"run.duration": 3.0, "run.seed": 2})
    res = compare_runs(runs["fig4"], other)
    assert res["max_abs_diff"]["x"] > 0.0 and res["max_abs_diff"]["z"] > 0.0
    assert res["max_abs_diff"]["phi"] == 0.0  # same references
    assert set(res["families"]["x"]["per_agent"]) == {str(i) for i in range(1, 7)}
    fig = Path(res["figures"][0])
    assert fig.parent == other / "compare_fig4"
    assert_valid_png(fig)


def test_compare_aligns_by_time_when_rounds_differ(runs: dict[str, Path],
                                                   tmp_path: Path) -> None:
    coarse = _simulate(tmp_path, "fig4_dt2", "fig4_ad_dat.toml",
                       **{"run.duration": 3.0, "run.dt": 0.002})
    res = compare_runs(runs["fig4"], coarse, plot=False)
    assert res["aligned_by"] == "t" and res["rounds"] == 1500
    assert 0.0 < res["max_abs_diff"]["x"] < 5.0


def test_compare_rejects_mismatched_runs(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(DatMeshError, match=r"agent sets differ.*\[1, 2, 3, 4, 5, 6\]"):
        compare_runs(runs["fig4"], runs["fig11"], plot=False)
    with pytest.raises(DatMeshError, match="does not exist"):
        compare_runs(runs["fig4"], tmp_path / "missing", plot=False)
    half = tmp_path / "half"
    half.mkdir()
    shutil.copy(runs["fig4"] / "summary.json", half)
    with pytest.raises(DatMeshError, match="no trajectory.csv"):
        compare_runs(half, runs["fig4"], plot=False)


def test_cli_handlers(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    p = argparse.ArgumentParser(prog="dat-mesh")
    sub = p.add_subparsers(dest="command", required=True)
    report_cli.add_parser(sub)
    compare_cli.add_parser(sub)
    a = p.parse_args(["report", str(runs["fig4"]), "--quiet"])
    assert a.func(a) == 0 and (runs["fig4"] / "report" / "index.html").is_file()
    a = p.parse_args(["compare", str(runs["fig4"]), str(runs["fig4"]), "--no-plot",
                      "--tol", "1e-12"])
    assert a.func(a) == 0
    out = capsys.readouterr().out
    assert "max |x_a - x_b| = 0 over 18000 rows" in out
    # fig6 here steps 5 ms: aligned on the instants both recorded, and far from fig4
    a = p.parse_args(["compare", str(runs["fig4"]), str(runs["fig6"]), "--no-plot", "--json",
                      "--tol", "1e-12"])
    assert a.func(a) == 1
    res = json.loads(capsys.readouterr().out)
    assert res["aligned_by"] == "t" and res["rounds"] == 600
