"""The network table says what its counts mean: a healthy run's re-sent copies apart from the
drops that mean something, which are highlighted, and a footnote saying which is which."""

from __future__ import annotations

import io

from rich.console import Console

from dat_mesh.results import tables


def render(*things: object, width: int = 100) -> str:
    out = Console(width=width, file=io.StringIO(), record=True, color_system="truecolor")
    for t in things:
        out.print(t)
    return out.export_text(styles=False)


def summary(drops: dict) -> dict:
    msgs = {a: {"est_out": 3000, "est_in": 6000, "resent": 20} for a in drops}
    return {"run_id": "r", "mode": "run", "messages": msgs, "drops": drops,
            "telemetry_gaps": {a: 0 for a in drops}, "rounds": 3000}


def rows(text: str) -> dict[str, list[str]]:
    out = {}
    for line in text.splitlines():
        if "│" in line:
            cells = [c.strip() for c in line.strip().strip("│").split("│")]
            out[cells[0]] = cells
    return out


def test_a_clean_runs_copies_are_not_drops():
    # measured: a clean lock-step Fig. 4 run, 3,000 rounds, had late 597-1038 and stale
    # 156-524 per agent; nothing else
    s = summary({"1": {"late": 829, "stale": 156}, "4": {"late": 1038, "stale": 524,
                                                         "duplicate": 2}})
    text = render(tables.network_table(s), tables.network_legend(s))
    r = rows(text)
    head = next(line for line in text.splitlines() if "┃" in line)
    assert [c.strip() for c in head.strip().strip("┃").split("┃")][4:6] == ["late/dup", "refused"]
    assert r["1"][4:6] == ["985", "0"] and r["4"][4:6] == ["1564", "0"]
    assert "late/dup: copies of rounds already past or superseded" in " ".join(text.split())
    assert "refused:" not in text.split("late/dup:")[-1].split(".")[0]


def test_drops_that_mean_something_are_highlighted_and_summed():
    s = summary({"1": {"late": 10, "auth": 3}, "2": {"stale": 4, "window": 2, "auth": 1}})
    r = rows(render(tables.network_table(s)))
    assert r["1"][4:6] == ["10", "auth=3"] and r["2"][4:6] == ["4", "auth=1, window=2"]
    cell = tables._refused({"auth": 3})
    assert cell.startswith("[bold red]") and "auth=3" in cell
    assert tables.network_legend(s).startswith("[bold red]refused: auth=4, window=2")


def test_the_legend_is_in_run_help():
    from dat_mesh.cli.main import build_parser

    parser = build_parser()
    run = next(a for a in parser._actions if a.dest == "command").choices["run"]
    text = " ".join(run.format_help().split())
    assert "late/dup: copies of rounds already past or superseded" in text
    assert "auth (not sealed for this receiver in this run)" in text
    assert "equivocation (a second value for a round)" in text
