"""What the drills print: an expected refusal reads as one, cells wrap between words, and a
drill that did not separate the laws says why (a horizon too short, when it was)."""

from __future__ import annotations

import io
import json

from rich.console import Console

from dat_mesh.cli.drill import print_drill, separation_hint
from dat_mesh.cli.intrude import intrude_table
from dat_mesh.cli.main import main

REASON = ("a command or meta the supervisor did not send reached the agents: dat/intrude/cmd/all "
          "(forged stop) from an unauthenticated sender")
REFUSED = ("RuntimeFailure: cannot open a zenoh session: Can not create a new TLS listener "
           "or connection: invalid peer certificate: UnknownIssuer")


def intrude_result() -> dict:
    def run(verdict: str, reasons: list[str], rogues: dict) -> dict:
        return {"verdict": verdict, "reasons": reasons, "tail_max_error": 0.03,
                "error_bound": 0.06, "max_abs_diff_x": 0.0 if verdict == "pass" else 2.1,
                "rounds": 1500, "horizon": 1500, "rogues": rogues,
                "agent_drops": {"auth": 120, "late": 40}, "supervisor_drops": {"auth": 9},
                "detected": [{"key": "dat/intrude/cmd/all", "reason": "unsent command",
                              "count": 3, "applied": verdict != "pass"}]}

    sent = {"spoof": 100, "replay": 40}
    return {"scenario": "fig4_ad_dat", "clock": "lock-step", "secure_held": True,
            "insecure_hurt": True,
            "runs": {"secure": run("pass", [], {
                "outsider": {"connected": False, "sent": {}, "error": REFUSED},
                "insider": {"connected": True, "sent": sent}}),
                "insecure": run("fail", [REASON], {"outsider": {"connected": True,
                                                                "sent": sent}})}}


def render(table: object, width: int = 80) -> str:
    out = Console(width=width, file=io.StringIO(), record=True)
    out.print(table)
    return out.export_text()


def test_the_outsiders_refusal_reads_as_the_expected_outcome():
    text = " ".join(render(intrude_table(intrude_result()), width=120).replace("│", " ").split())
    assert "outsider: refused at the link, as expected" in text
    assert "insider: connected (it holds a genuine identity)" in text
    assert "outsider: connected" in text  # the insecure run's, where nothing refuses it


def test_an_unexpected_refusal_or_link_is_flagged():
    from dat_mesh.cli.intrude import rogue_link

    assert rogue_link(True, "insider", {"connected": False, "error": "x"}).startswith(
        "[bold red]insider: could not connect")
    assert "connected without credentials" in rogue_link(True, "outsider", {"connected": True})
    # no router on the port: nothing refused the outsider, so nothing was shown
    down = rogue_link(True, "outsider", {"connected": False, "error": REFUSED, "listening": False})
    assert down.startswith("[bold red]outsider: could not reach the router")
    up = rogue_link(True, "outsider", {"connected": False, "error": REFUSED, "listening": True})
    assert up.startswith("[green]outsider: refused at the link, as expected")


def test_a_rogue_says_whether_a_router_was_there_to_refuse_it(tmp_path):
    """The outsider's report, from the rogue's real entry point and a real zenoh session:
    against a port where nothing listens it says so; against a listener that does not speak
    its TLS (a bare TCP socket) it says something was there to turn it away."""
    import contextlib
    import json
    import socket
    import threading

    from dat_mesh.net.zconf import free_port
    from dat_mesh.procs import rogue

    def report(endpoint: str) -> dict:
        out = tmp_path / "report.json"
        assert rogue.main(["--connect", endpoint, "--run", "r", "--report", str(out),
                           "--families", "", "--timeout", "5"]) == 0
        return json.loads(out.read_text())

    none = report(f"tls/127.0.0.1:{free_port()}")
    assert none["connected"] is False and none["listening"] is False, none
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(8)
        s.settimeout(0.2)
        stop = threading.Event()

        def hang_up() -> None:  # a router that turns every connection away at once
            while not stop.is_set():
                with contextlib.suppress(OSError):
                    s.accept()[0].close()

        t = threading.Thread(target=hang_up, daemon=True)
        t.start()
        try:
            there = report(f"tls/127.0.0.1:{s.getsockname()[1]}")
        finally:
            stop.set()
            t.join(5)
    assert there["connected"] is False and there["listening"] is True, there


def test_intrude_cells_wrap_between_words_at_80_columns():
    text = render(intrude_table(intrude_result()))
    assert max(map(len, text.splitlines())) <= 80
    cells = " ".join(line.split("│")[3] for line in text.splitlines() if line.count("│") == 4)
    words = cells.split()
    for w in REASON.split():  # every word of the reason whole, none cut at the cell's edge
        assert w in words, (w, words)


def drill(base_ok: bool, robust_ok: bool, duration: float, full: float = 30.0) -> dict:
    def run(law: str, ok: bool) -> dict:
        return {"law": law, "tail_max_error": 0.04 if ok else 1.06, "error_bound": 0.06,
                "settling_time": 0.5 if ok else None, "converged": ok,
                "tail_window": [duration * 2 / 3, duration]}

    return {"scenario": "fig8_aa_dat", "mode": "simulate", "baseline": run("dat", base_ok),
            "robust": run("aa-dat", robust_ok), "duration": duration, "scenario_duration": full,
            "robust_tracks_where_baseline_fails": robust_ok and not base_ok}


def test_a_short_horizon_is_named_when_the_drill_did_not_separate_the_laws():
    h = separation_hint(drill(False, False, 2.0))
    assert h.startswith("the robust law did not track over the tail 1.333..2 s (error 1.06 "
                        "against 0.06; it never settled)")
    assert "the horizon of 2 s may be too short" in h and "try --duration 30" in h
    h = separation_hint(drill(True, True, 2.0))
    assert h.startswith("the baseline tracked too") and "too short for the attack" in h
    assert "too short" not in separation_hint(drill(True, True, 30.0))
    assert "`dat-mesh gains`" in separation_hint(drill(False, False, 30.0))


def test_drill_attack_prints_the_hint(capsys, tmp_path):
    # measured: AA-DAT's tail over [1.33, 2] is 1.06 (its observer has not converged yet)
    assert main(["drill", "attack", "fig8", "--sim", "--duration", "2", "--quiet", "--out",
                 str(tmp_path / "d")]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "the drill did not separate the laws" in out
    assert "why: the robust law did not track" in out and "try --duration 30" in out
    res = json.loads((tmp_path / "d" / "drill.json").read_text())
    assert res["duration"] == 2.0 and res["scenario_duration"] == 30.0
    print_drill(res)  # the same from the file alone
    assert "try --duration 30" in " ".join(capsys.readouterr().out.split())
