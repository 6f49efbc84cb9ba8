"""``dat-mesh drill intrude``: network-level attacks against the secure runtime and against
``--insecure``, side by side.

Three networked runs of the scenario under one run id (so the last two also face a replay
from a run that reused it):

1. ``warm-up`` (secure): an eavesdropper holding that run's agent 1 identity captures raw
   sealed estimates of its neighbours (agents 2 and 3);
2. ``secure``: two rogue processes (:mod:`dat_mesh.procs.rogue`), an outsider with no credentials
   (mutual TLS refuses it at the link) and an insider holding agent 3's identity (it may put
   agent 3's keys only), run every attack family; both replay the warm-up's capture (the
   insider's replays of agent 3's samples pass the access control and fail authentication);
3. ``insecure``: the same attacks (credentials are moot), replaying the warm-up's recording.

What "held" means depends on the clock. Lock-step: the secure run equals the simulator to the
bit and reaches its horizon. Real time (where no two runs have the same bits): the secure run
reaches its horizon and passes, as the unattacked warm-up does, with no hostile message
applied.

The table gives, per run: the effect (verdict, tail error, |x - x_sim|, rounds reached, why
the verdict is what it is), what the rogues sent per family and whether they could connect at all, what
the agents and the supervisor dropped, by reason, and what the supervisor detected.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from rich.markup import escape

from dat_mesh.cli import common

if TYPE_CHECKING:
    from rich.table import Table

    from dat_mesh.net.zconf import AgentMode

RUN_ID = "intrude"
INSIDER = 3  # the agent whose identity the insider holds


ROGUE_NICE = 10  # a real-time drill's rogues: their CPU priority below the run's (os.nice)


def _rogue(role: str, *extra: str, families: tuple[str, ...] | None = None) -> tuple[str, list[str]]:
    """A rogue companion of the drill's run (every attack family unless ``families``)."""
    if families is None:
        from dat_mesh.procs.rogue import FAMILIES

        families = FAMILIES
    return role, [sys.executable, "-m", "dat_mesh.procs.rogue", "--run", "{run}", "--connect",
                  "{endpoint}", "--report", "{out}/" + role + ".json", "--families",
                  ",".join(families), *extra]


def intrude_drill(path: Path, out: Path, *, duration: float, overrides: dict,
                  progress: bool = True, mode: AgentMode = "peer") -> dict:
    from dat_mesh.procs.supervisor import RunOptions, run_networked
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    base = {**overrides, "run.duration": duration}
    clock = with_overrides(load_scenario(path), **base).run.clock
    warm = out / "warm-up"
    plans = [
        # an eavesdropper holding the warm-up's agent 1 identity sees its neighbours' (2, 3)
        # sealed estimates, which the insider (agent 3) will replay as its own
        ("warm-up", warm, False, [_rogue("eavesdropper", "--capture-out", str(warm / "capture.bin"),
                                         "--identity", "{creds}/agent-1", families=())],
         base),
        ("secure", out / "secure", False, [
            _rogue("outsider", "--replay-from", str(warm / "capture.bin")),
            _rogue("insider", "--identity", f"{{creds}}/agent-{INSIDER}",
                   "--replay-from", str(warm / "capture.bin"))], base),
        ("insecure", out / "insecure", True, [
            _rogue("outsider", "--replay-from", str(warm / "recording.mcap"))], base),
    ]
    results: dict = {"scenario": path.stem, "clock": clock, "runs": {}}
    if clock == "real-time":
        # below the run on the CPU: a real-time verdict must judge the defences, not an
        # attacker that shares the cores and takes them (a lock-step one does not depend on
        # the CPU, and there a rogue starved by other work would strike after the run ended)
        plans = [(lb, d, ins, [(r, [*argv, "--nice", str(ROGUE_NICE)]) for r, argv in rg], ov)
                 for lb, d, ins, rg, ov in plans]
    for label, d, insecure, rogues, ov in plans:
        s = run_networked(RunOptions(scenario_path=path, out=d, overrides=ov, progress=progress,
                                     mode=mode, run_id=RUN_ID, insecure=insecure,
                                     companions=rogues))
        results["runs"][label] = _digest(s, d, [r for r, _ in rogues])
    sec, ins = results["runs"]["secure"], results["runs"]["insecure"]
    results["secure_held"] = held(sec, clock)
    results["insecure_hurt"] = ins["verdict"] != "pass"
    return results


def held(run: dict, clock: str) -> bool:
    """Whether a run under attack held: it reached its horizon, passed, and nothing hostile
    changed what the agents computed; in lock-step it also equals the simulator to the bit.
    An insider caught (its forged values named, refused by the receivers) leaves a held run's
    verdict alone: the evidence fails a verdict only for what was computed with."""
    ok = (run["verdict"] == "pass" and run["rounds"] == run["horizon"]
          and not any(d["applied"] for d in run["detected"]))
    if clock == "lock-step":
        ok = ok and (run["max_abs_diff_x"] or 0.0) == 0.0
    return ok


def _digest(s: dict, d: Path, rogues: list[str]) -> dict:
    drops: dict[str, int] = {}
    for per in s.get("drops", {}).values():
        for reason, n in (per or {}).items():
            drops[reason] = drops.get(reason, 0) + n
    reports = {}
    for r in rogues:
        p = d / f"{r}.json"
        reports[r] = json.loads(p.read_text()) if p.exists() else {"connected": False,
                                                                    "error": "no report"}
    return {"dir": str(d), "verdict": s["verdict"], "reasons": s.get("verdict_reasons", []),
            "tail_max_error": s.get("tail_max_error"), "error_bound": s.get("error_bound"),
            "unmarked_verdict": s.get("unmarked_verdict", s["verdict"]),
            "equivocation": sorted({i["sender"] for i in s.get("intrusions", [])
                                    if i["reason"] == "equivocation"}),
            "max_abs_diff_x": s["simulator"].get("max_abs_diff_x"), "rounds": s.get("rounds"),
            "horizon": round(s["duration"] / s["dt"]), "security": s.get("security", {}),
            "agent_drops": drops, "supervisor_drops": s.get("supervisor_drops", {}),
            "detected": [{k: i.get(k) for k in ("sender", "key", "reason", "count", "applied")}
                         for i in s.get("intrusions", [])],
            "rogues": reports}


def _sent(run: dict) -> dict[str, int]:
    out: dict[str, int] = {}
    for rep in run["rogues"].values():
        for fam, n in rep.get("sent", {}).items():
            out[fam] = out.get(fam, 0) + n
    return out


def rogue_link(secure: bool, role: str, report: dict) -> str:
    """Whether a rogue got a link, read against what the run's security promises: in the
    secure run the outsider (no credentials) must be refused at the link, and that reads as
    the drill's expected outcome, not as a failure, where the router was there to refuse it
    (its port answered); anyone else refused is one."""
    if report.get("connected"):
        if secure and role == "outsider":
            return f"[bold red]{role}: connected without credentials[/]"
        return f"{role}: connected" + (" (it holds a genuine identity)" if role == "insider" else "")
    error = escape(_clip(report.get("error", "no report")))
    if secure and role == "outsider" and report.get("listening") is False:
        return (f"[bold red]{role}: could not reach the router[/] (nothing answered on its port, "
                f"so nothing was refused; {error})")
    if secure and role == "outsider":
        return (f"[green]{role}: refused at the link, as expected[/] (no certificate: mutual TLS "
                f"turned it away; {error})")
    return f"[bold red]{role}: could not connect[/] ({error})"


def _clip(text: str, most: int = 120) -> str:
    """``text`` up to ``most`` characters, cut between words."""
    if len(text) <= most:
        return text
    return text[:most].rsplit(" ", 1)[0] + " ..."


def intrude_table(res: dict) -> Table:
    from rich.table import Table

    from dat_mesh.console import fmt

    sec, ins = res["runs"]["secure"], res["runs"]["insecure"]
    t = Table(title=f"intrusion drill {res['scenario']}: secure default against --insecure")
    for c in ("", "secure", "insecure"):
        t.add_column(c, overflow="fold")  # wraps between words; folds only a longer word

    def both(f: Callable[[dict], str]) -> None:
        t.add_row(f.__doc__, f(sec), f(ins))

    def verdict(r: dict) -> str:
        """verdict"""
        color = "green" if r["verdict"] == "pass" else "red"
        return f"[{color}]{r['verdict']}"

    def tail(r: dict) -> str:
        """tail error (bound)"""
        return f"{fmt(r.get('tail_max_error'))} ({fmt(r.get('error_bound'))})"

    def diff(r: dict) -> str:
        """max |x - x_sim|"""
        return fmt(r["max_abs_diff_x"])

    def rounds(r: dict) -> str:
        """rounds reached"""
        return f"{r['rounds']} of {r['horizon']}"

    def why(r: dict) -> str:
        """why"""
        return "\n".join(escape(x) for x in r["reasons"]) or "-"

    def connected(r: dict) -> str:
        """rogues connected"""
        return "\n".join(rogue_link(r is sec, k, v) for k, v in r["rogues"].items())

    def sent(r: dict) -> str:
        """sent, by family"""
        return ", ".join(f"{k} {v}" for k, v in sorted(_sent(r).items())) or "0"

    def dropped(r: dict) -> str:
        """dropped by agents"""
        return ", ".join(f"{k} {v}" for k, v in sorted(r["agent_drops"].items())) or "0"

    def sup(r: dict) -> str:
        """dropped by supervisor"""
        return ", ".join(f"{k} {v}" for k, v in sorted(r["supervisor_drops"].items())) or "0"

    def detected(r: dict) -> str:
        """detected"""
        n = sum(i["count"] for i in r["detected"])
        applied = sum(i["count"] for i in r["detected"] if i["applied"])
        return f"{n} hostile messages ({applied} reached the agents)"

    for f in (verdict, tail, diff, rounds, why, connected, sent, dropped, sup, detected):
        both(f)
    rt = res.get("clock") == "real-time"
    t.caption = (("the secure run passes as the unattacked warm-up did; the insecure one does not"
                  if rt else "the secure run equals the simulator; the insecure one does not")
                 if res["secure_held"] and res["insecure_hurt"] else
                 "[red]the secure run was hurt" if not res["secure_held"] else
                 "the attacks did not hurt even the insecure run")
    return t


def print_intrude(res: dict) -> None:
    from dat_mesh.console import console

    console.print(intrude_table(res))


def cmd_intrude(a: argparse.Namespace) -> int:
    out = Path(a.out) if a.out else common.default_out(f"intrude-{Path(a.scenario).stem}")
    res = intrude_drill(Path(a.scenario), out, duration=a.duration,
                        overrides=common.overrides_from_args(a), progress=not a.quiet, mode=a.mode)
    (out / "intrude.json").write_text(json.dumps(res, indent=2) + "\n")
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print_intrude(res)
        print(f"wrote {out}/intrude.json")
    return 0 if res["secure_held"] or not a.check else 1


def add_parser(dsub: argparse._SubParsersAction) -> None:
    """``drill intrude``, under ``drill``'s subparsers."""
    di = dsub.add_parser("intrude", help="network-level attacks (spoofed estimates, replay, "
                         "forged commands and telemetry, flood, fuzz) against the secure "
                         "runtime and --insecure, side by side")
    di.add_argument("scenario", help="a scenario (a name such as fig4, or a TOML file; lock-step "
                    "or, with --set run.clock=\"real-time\", real time)")
    di.add_argument("--out", help="drill directory (default runs/intrude-<name>-<time>)")
    di.add_argument("--duration", type=float, default=3.0,
                    help="simulated seconds of each run (default 3)")
    di.add_argument("--set", action="append", metavar="KEY=VALUE", help=common.SET_HELP)
    di.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of the run's processes")
    di.add_argument("--json", action="store_true", help="print the result as JSON")
    di.add_argument("--quiet", action="store_true", help="no progress bars")
    di.add_argument("--check", action="store_true",
                    help="exit 1 unless the secure run held (lock-step: equal to the "
                    "simulator; real time: passing, as the unattacked warm-up)")
    di.set_defaults(func=cmd_intrude)
