"""A run's summary as terminal tables: the verdict, the phases, the network's messages."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from dat_mesh.console import fit, fmt
from dat_mesh.protocol.wire import EXPECTED_REASONS
from dat_mesh.results.legend import FOOTNOTE
from dat_mesh.spec.metrics import phase_outcome, summary_outcome

#: a verdict as the verdict table shows it (an interrupted run stopped: it did not fail)
_VERDICT_MARKUP = {"pass": "[green]pass", "fail": "[red]fail", "interrupted": "[yellow]interrupted"}


def verdict_table(summary: dict) -> Table:
    t = Table(title=f"{summary['scenario']} ({summary['mode']}, {summary['clock']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    rows = [
        ("law", summary.get("law")),
        ("rounds", summary.get("rounds")),
        ("tail window [s]", "{:g}..{:g}".format(*summary["tail_window"])),
        ("tail max error", fmt(summary["tail_max_error"])),
        ("error bound", fmt(summary["error_bound"])),
        ("settling time [s]", fmt(summary["settling_time"])),
        ("expected", "track" if summary["expected"] == "track" else "fail (error above bound)"),
        ("tracked", "yes" if summary["converged"] else "no"),
        ("verdict", _VERDICT_MARKUP.get(summary["verdict"], "[red]fail")
         + f": {escape(summary_outcome(summary))}"),
        ("wall seconds", fmt(summary.get("wall_seconds"), 3)),
    ]
    for k, v in rows:
        t.add_row(escape(k), str(v))  # "[s]" is not markup
    return fit(t)


def id_ranges(ids: list[int]) -> str:
    """Agent ids as a list, ``1,2,3,5``; more than 12 of them as runs, ``1..149,151..300``
    (runs of four or more ids)."""
    ids = sorted(ids)
    if len(ids) <= 12:
        return ",".join(map(str, ids))
    out: list[str] = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        if j - i >= 3:
            out.append(f"{ids[i]}..{ids[j]}")
        else:
            out.extend(str(a) for a in ids[i:j + 1])
        i = j + 1
    return ",".join(out)


def phase_table(summary: dict) -> Table | None:
    phases = summary.get("phases") or []
    if len(phases) <= 1:
        return None
    # fits 80 columns for six agents: one time column, the verdict words kept whole
    t = Table(title="phases (times in s)")
    t.add_column("t", no_wrap=True)
    for c in ("live", "components"):
        t.add_column(c, overflow="fold")
    t.add_column("settle", no_wrap=True)
    t.add_column("tail err")  # one per component: wraps between components
    verdicts = [phase_outcome(summary.get("expected", "track"), ph["verdict"])
                + (" (split)" if ph.get("split") else "") for ph in phases]
    t.add_column("verdict", min_width=max(map(len, verdicts)))
    for ph, verdict in zip(phases, verdicts, strict=True):
        comps = " | ".join(id_ranges(c) for c in ph["components"])
        t.add_row(f"{fmt(ph['start'])}..{fmt(ph['end'])}", id_ranges(ph["live"]), comps,
                  fmt(ph["settling_time"]),
                  " | ".join(fmt(e) for e in ph.get("component_errors") or [ph["tail_max_error"]]),
                  verdict)
    return fit(t)


#: Refused copies every healthy run has: ``late`` (a round the receiver is already past),
#: ``stale`` (an older copy of a round after a newer one) and ``duplicate`` (a copy seen
#: before): re-sends crossing on the wire. Counted, never applied, no sign of trouble; the
#: network table shows them apart from the drops that mean something.
BENIGN_REASONS = frozenset(EXPECTED_REASONS | {"stale", "duplicate"})

def split_drops(drops: dict[str, int]) -> tuple[int, dict[str, int]]:
    """(benign copies, the drops that mean something by reason) of one receiver's counts."""
    benign = sum(v for k, v in drops.items() if k in BENIGN_REASONS)
    return benign, {k: v for k, v in sorted(drops.items()) if k not in BENIGN_REASONS and v}


def _refused(bad: dict[str, int]) -> str:
    """The drops that mean something, highlighted; a plain 0 when there are none."""
    if not bad:
        return "0"
    return "[bold red]" + escape(", ".join(f"{k}={v}" for k, v in bad.items())) + "[/]"


def network_table(summary: dict) -> Table:
    if summary.get("hosts"):
        return _host_table(summary)
    t = Table(title=f"network run {summary.get('run_id', '')}")
    for c in ("agent", "est out", "est in", "resent", "late/dup", "refused", "tel gaps"):
        t.add_column(escape(c), justify="right")
    msgs = summary.get("messages", {})
    drops = summary.get("drops", {})
    gaps = summary.get("telemetry_gaps", {})
    for a in sorted(msgs, key=int):
        m = msgs[a]
        benign, bad = split_drops(drops.get(a, {}))
        t.add_row(a, str(m.get("est_out", "-")), str(m.get("est_in", "-")), str(m.get("resent", "-")),
                  str(benign), _refused(bad), str(gaps.get(a, "-")))
    _caption(t, summary)
    return fit(t)


def _host_table(summary: dict) -> Table:
    """Agent hosts: one row per host process (its block, block messages, drops)."""
    t = Table(title=f"network run {summary.get('run_id', '')} (agent hosts)")
    for c in ("host", "agents", "blk out", "blk in", "resent", "late/dup", "refused", "tel gaps"):
        t.add_column(escape(c), justify="right")
    hosts = summary["hosts"]
    gaps = summary.get("telemetry_gaps", {})
    for h, b in enumerate(hosts["blocks"]):
        st = hosts.get("status", {}).get(str(h), {})
        m, d = st.get("msgs", {}), st.get("drops", {})
        benign, bad = split_drops(d)
        t.add_row(str(h), b if isinstance(b, str) else id_ranges(b),
                  str(m.get("blk_out", "-")), str(m.get("blk_in", "-")), str(m.get("resent", "-")),
                  str(benign), _refused(bad), str(gaps.get(f"host-{h}", "-")))
    _caption(t, summary)
    return fit(t)


def network_legend(summary: dict) -> str:
    """The footnote printed under the network table, after this run's refusals in all."""
    seen: dict[str, int] = {}
    per = (summary.get("drops") or {}).values() if not summary.get("hosts") else [
        st.get("drops", {}) for st in (summary["hosts"].get("status") or {}).values()]
    for d in per:
        for k, v in split_drops(d or {})[1].items():
            seen[k] = seen.get(k, 0) + v
    head = ("[bold red]refused: " + escape(", ".join(f"{k}={v}" for k, v in seen.items()))
            + "[/]\n") if seen else ""
    return head + escape(FOOTNOTE)


def _caption(t: Table, summary: dict) -> None:
    rps = summary.get("rounds_per_second")
    ref = summary.get("simulator") or {}
    sim = (f"simulator: tail {fmt(ref.get('tail_max_error'))}, verdict {ref.get('verdict')}, "
           f"max |x - x_sim| {fmt(ref.get('max_abs_diff_x'))}\n") if ref else ""
    t.caption = sim + (f"{summary.get('rounds')} rounds in {fmt(summary.get('wall_seconds'), 3)} s = "
                 f"{fmt(rps, 4)} rounds/s; recorded {summary.get('recorded_messages')} messages"
                 + ("; INTERRUPTED" if summary.get("interrupted") else ""))
