"""``dat-mesh chaos``: random fault schedules in the simulated world (see
:mod:`dat_mesh.sim.chaos`); exit 1 on any failure."""

from __future__ import annotations

import argparse
import json
from typing import Any


def cmd_chaos(a: argparse.Namespace) -> int:
    from dat_mesh import console as con
    from dat_mesh.engine.drills import Knobs as DrillKnobs
    from dat_mesh.engine.lockstep import Knobs
    from dat_mesh.sim import chaos
    from dat_mesh.spec import metrics
    from dat_mesh.spec.scenario import load_scenario

    full = load_scenario(a.scenario)
    if a.explain < 0:
        raise SystemExit(f"dat-mesh chaos: --explain {a.explain}: N must be >= 1 (0: none)")
    if a.explain and a.replay is not None:
        raise SystemExit(f"dat-mesh chaos: --explain {a.explain} explains a campaign's "
                         f"schedules, not a --replay; leave one out")
    if a.explain and full.run.clock != "real-time":
        raise SystemExit(f"dat-mesh chaos: --explain needs a real-time scenario (it explains "
                         f"tail errors past the simulator's); {full.name} is lock-step")
    if a.faults_in_tail and full.run.clock != "real-time":
        raise SystemExit(f"dat-mesh chaos: --faults-in-tail is for a real-time scenario (where "
                         f"the tail error is judged); {full.name} is lock-step")
    base = chaos.shorten(full, a.duration)
    _warn_moved(full, base)
    off = set(a.disable or [])
    knobs: chaos.Broken = Knobs(resend="resend" not in off,
                                answer_limit="answer-limit" not in off,
                                answer_next="answer-next" not in off)
    if "token-wait" in off:
        if len(off) > 1:
            raise SystemExit("dat-mesh chaos: --disable token-wait (the supervisor's rule) "
                             "goes alone, not with an agent's")
        knobs = DrillKnobs(await_token=False)
    extra = (f" --duration {a.duration:g}" if a.duration != chaos.DURATION else "") + "".join(
        f" --disable {d}" for d in (a.disable or [])) + (
        " --faults-in-tail" if a.faults_in_tail else "")
    if a.replay is not None:
        r = chaos.replay(base, a.replay, a.keep, knobs, tail_faults=a.faults_in_tail)
        sched = chaos.parse_keep(chaos.draw(base, a.replay, tail_faults=a.faults_in_tail), a.keep)
        if a.json:
            print(json.dumps({"seed": a.replay, "failed": r.failed, "faults": sched.describe(),
                              "drops": r.drops, "virtual_seconds": r.t_virtual,
                              "tail_errors": r.tails}, indent=2))
        else:
            for line in sched.describe() or ["no faults"]:
                print(f"  {line}")
            for inv, why in r.failed.items():
                print(f"FAIL {inv}: {why}")
            if r.tails is not None:
                w, m = r.tails
                print(f"tail error {w:.4g} (the simulator's {m:.4g}: {w / m:.2f}x)")
            print("pass" if not r.failed else "fail", f"({r.t_virtual:.3f} s virtual, "
                  f"{r.wall:.2f} s wall)")
        return 1 if r.failed else 0
    with con.progress_bar(f"chaos {base.name}", a.schedules, not a.json) as upd:
        c = chaos.campaign(base, getattr(a, "scenario_as_given", a.scenario), a.schedules,
                           a.seed, knobs=knobs, progress=upd, cli_extra=extra, jobs=a.jobs,
                           tail_faults=a.faults_in_tail)
    explained = (_explain(base, c, a.explain, not a.json, a.faults_in_tail) if a.explain
                 else None)
    if a.json:
        print(json.dumps({**c.to_dict(), **({} if explained is None else
                                            {"explained": explained})}, indent=2))
    else:
        _chaos_table(c)
        if explained is not None:
            _explained_table(explained, metrics.tail_window(base))
    return 0 if c.ok else 1


def _explain(base: Any, c: Any, n: int, show: bool, tail_faults: bool = False) -> list[dict]:
    """The ``n`` worst real-time schedules past the factor, each fault replayed alone."""
    from dat_mesh import console as con
    from dat_mesh.sim import chaos

    worst = [(r, s) for r, s in sorted(c.ratios, reverse=True) if r > chaos.RT_FACTOR][:n]
    out = []
    with con.progress_bar("explaining", len(worst), show) as upd:
        for i, (r, s) in enumerate(worst):
            out.append(chaos.explain_rt(base, chaos.draw(base, s, tail_faults=tail_faults),
                                        ratio=r))
            upd(i + 1, len(worst))
    return out


def _explained_table(explained: list[dict], tail: Any) -> None:
    """What each explained schedule's ratio comes from, and a count by culprit."""
    from collections import Counter

    if not explained:
        print("no schedule past the factor: nothing to explain")
        return
    by = Counter((e["kind"], e["in_tail"]) for e in explained)
    print(f"past the factor, by the fault that alone takes the tail error there "
          f"(tail window [{tail[0]:g}, {tail[1]:g}] s):")
    for (kind, in_tail), count in by.most_common():
        if kind == "clocks and jitter":
            where = ""
        elif kind == "a combination":
            where = (" (one of its faults in the tail window)" if in_tail else
                     " (all its faults before the tail window)")
        else:
            where = " in the tail window" if in_tail else " before the tail window"
        print(f"  {count:3d}  {kind}{where}")
    for e in explained:
        print(f"seed {e['seed']}: {e['ratio']:.2f}x; clocks and jitter alone "
              f"{e['clocks_and_jitter']:.2f}x")
        for text, r in e["alone"]:
            print(f"    {r:5.2f}x  {text}")


def _warn_moved(full: Any, short: Any) -> None:
    """Shortening scales the events into the new horizon: say where each one went."""
    import sys

    from dat_mesh.spec.checks import describe_event

    moved = [f"{describe_event(a)} -> {b.t:.4g} s" for a, b in zip(full.events, short.events,
                                                                     strict=True) if a.t != b.t]
    if moved:
        print(f"dat-mesh chaos: warning: run.duration {full.run.duration:g} s -> "
              f"{short.run.duration:g} s moves the events with it: {'; '.join(moved)}",
              file=sys.stderr)


def _chaos_table(c: Any) -> None:
    from rich.table import Table

    from dat_mesh import console as con

    t = Table(title=f"chaos {c.scenario}: {c.schedules} schedules, "
                    f"{c.schedules / c.wall if c.wall else 0:.1f} schedules/s")
    t.add_column("invariant")
    t.add_column("passed", justify="right")
    t.add_column("failed", justify="right")
    for inv in c.passed:
        t.add_row(inv, str(c.passed[inv]), str(c.failed[inv]))
    t.caption = (f"slowest run: seed {c.slowest[1]}, {c.slowest[0]:.2f} s wall; "
                 f"{c.virtual:.1f} s virtual in {c.wall:.1f} s wall")
    con.console.print(con.fit(t))
    tr = c.tail_ratio()
    if tr is not None:
        print(f"tail error over the simulator's: median {tr['median']:.2f}x, p90 {tr['p90']:.2f}x, "
              f"worst {tr['max']:.2f}x (seed {tr['worst_seed']}); within {tr['factor']:g}x in "
              f"{tr['within']} of {tr['of']} schedules")
    for f in c.failures:
        print(f"seed {f['seed']}: " + "; ".join(f"{k}: {v}" for k, v in f["invariants"].items()))
        for line in f["faults"]:
            print(f"    {line}")
        print(f"  replay: {f['replay']}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    ch = sub.add_parser("chaos", help="random fault schedules in the simulated world, "
                        "with invariants checked after each")
    ch.add_argument("scenario", help="a scenario (a name or a TOML file): lock-step, or "
                    "real-time (clocks with skew and jitter, judged by its bound)")
    ch.add_argument("--schedules", type=int, default=100, help="how many schedules (default 100)")
    ch.add_argument("--seed", type=int, default=0, help="schedule s uses seed SEED + s")
    ch.add_argument("--duration", type=float, default=0.2,
                    help="run time of the shortened lock-step scenario, s (its events scaled "
                    "into it; a real-time one keeps its own)")
    ch.add_argument("--replay", type=int, metavar="SEED", help="run exactly one schedule")
    ch.add_argument("--keep", help="with --replay: only these faults (as a failure prints)")
    ch.add_argument("--jobs", type=int, default=1,
                    help="worker processes (default 1; the results do not depend on it)")
    ch.add_argument("--disable", action="append",
                    choices=["resend", "answer-limit", "answer-next", "token-wait"],
                    help=argparse.SUPPRESS)  # break a rule on purpose: the campaign's own test
    ch.add_argument("--explain", type=int, default=0, metavar="N",
                    help="real time: replay the N worst schedules past the factor with each "
                    "fault alone, and say which fault takes the tail error there")
    ch.add_argument("--faults-in-tail", action="store_true",
                    help="real time: draw the network faults anywhere in the run, the tail "
                    "window too (by default they heal before it, and every schedule is held "
                    "to 2x the simulator's tail error)")
    ch.add_argument("--json", action="store_true", help="print the results as JSON")
    ch.set_defaults(func=cmd_chaos)
