"""``dat-mesh inject``: attach to a live real-time run and inject into named agents."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dat_mesh.errors import RuntimeFailure, ScenarioError, WireError
from dat_mesh.net.security import identity_arg
from dat_mesh.protocol import wire
from dat_mesh.protocol.identity import INJECT
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.scenario import load_scenario, with_overrides

if TYPE_CHECKING:
    from dat_mesh.net.zconf import AgentMode


@dataclass(frozen=True)
class Applied:
    """What one agent's sampled telemetry (``tel/<i>``, at most 30 rows a second) showed of
    the injection: rows of its window seen, rows with a nonzero d among them, the last d."""

    rows: int = 0
    nonzero: int = 0
    last_d: tuple[float, ...] | None = None


@dataclass(frozen=True)
class AdhocResult:
    """What ``dat-mesh inject`` sent (samples, to which agents, over which run times [s]) and
    what each agent's sampled telemetry showed it applied (``applied``)."""

    sent: int
    agents: list[int]
    start: float
    stop: float
    applied: dict[int, Applied]

    def lines(self) -> list[str]:
        """What it sent, and what the agents applied, for people."""
        who = ",".join(map(str, self.agents))
        out = [f"sent {self.sent} control samples to agents {who} over run time "
               f"{self.start:.3g}..{self.stop:.3g} s"]
        for a in self.agents:
            ap = self.applied.get(a, Applied())
            if not ap.rows:
                out.append(f"  agent {a}: no telemetry row of that window reached us")
                continue
            d = "" if ap.last_d is None else f"; last d = {list(ap.last_d)}"
            out.append(f"  agent {a}: applied a nonzero d in {ap.nonzero} of {ap.rows} sampled "
                       f"rows of that window{d}")
        return out


#: s to keep reading the agents' telemetry after the last sample: rows of the window's end
TEL_GRACE = 0.5


def _applied(rows: list[tuple[float, tuple[float, ...]]], t0: float, t1: float) -> Applied:
    """The rows of run times [t0, t1] of one agent's sampled telemetry."""
    mine = sorted(r for r in rows if t0 <= r[0] <= t1)
    on = [d for _, d in mine if any(v != 0.0 for v in d)]
    return Applied(len(mine), len(on), mine[-1][1] if mine else None)


def inject_adhoc(*, scenario: Path, run_id: str, router: str, agents: list[int], kind: str,
                 params: dict, duration: float | None, period: float, mode: AgentMode = "peer",
                 identity: str | Path | None = None, insecure: bool = False,
                 zenoh_config: str | None = None, listen: str | None = None,
                 wait: float = 10.0, notify: Callable[[str], None] | None = None) -> AdhocResult:
    """Stream ``kind`` with ``params`` to ``agents`` until ``duration`` or Ctrl-C, from the run
    time at which the run's clock is found started; returns what was sent and over which run
    times (``notify`` hears when it starts). Samples carry the run's time, from the run's authenticated
    metadata; no metadata within ``wait`` seconds means no run answered (a RuntimeFailure).
    A secure run accepts them only from its ``inject`` identity (``--identity CREDS/inject``)."""
    from dat_mesh.net.transport import ZenohTransport
    from dat_mesh.net.zconf import agent_config
    from dat_mesh.procs.injector import Injector, InjectorConfig

    sc = load_scenario(scenario)
    n = sc.network.agents
    bad = [a for a in agents if not 1 <= a <= n]
    if bad:
        raise ScenarioError("--agents", bad, f"agent ids in 1..{n}")
    from dat_mesh.protocol.auth import keyring_for

    def plan_at(t0: float):  # the injection from run time t0: validated before connecting
        spec = {"kind": kind, "targets": sorted(agents), "start": t0, **params}
        if duration is not None:
            spec["stop"] = t0 + float(duration)
        horizon = t0 + (duration if duration is not None else 1e9)
        return with_overrides(sc, **{"injections": [spec], "run.clock": "real-time",
                                     "run.duration": max(horizon, sc.run.dt)})

    plan_at(0.0)
    ident = identity_arg(identity, insecure)  # secure by default: an identity, or --insecure
    keyring = keyring_for(ident.dir if ident is not None else None, insecure, run_id)

    async def main() -> AdhocResult:
        import signal
        import time

        from dat_mesh.net.meta import read_meta

        loop = asyncio.get_running_loop()
        zcfg = agent_config(router, mode, sc.network.lease_ms, listen=listen,
                            override=zenoh_config, identity=ident)
        tr = ZenohTransport.open(zcfg, loop)
        try:
            # the run's own clock: samples carry run time, which agents check against theirs
            try:
                # the start epoch once the clock has started: samples sent before it are
                # for rounds no agent is at yet (they were refused as ``window``)
                epoch = (await read_meta(tr, run_id, wait, keyring, started=True)).start
            except RuntimeFailure as e:
                raise RuntimeFailure(f"{e}; nothing was sent") from None
            if epoch > time.time():  # a start epoch a moment ahead (the agents' start lead)
                await asyncio.sleep(epoch - time.time())
            t0 = max(0.0, time.time() - epoch)
            plan = plan_at(t0)
            if notify is not None:
                notify(f"run {run_id}'s clock is at t = {t0:.3g} s: injecting into agents "
                       f"{','.join(map(str, sorted(agents)))}")
            cfg = InjectorConfig(run=run_id, scenario=plan, period=period, valid_for=5 * period,
                                 only=sorted(agents), duration=duration, token=False,
                                 keyring=keyring, identity=INJECT)
            inj = Injector(cfg, tr)
            for s in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(s, inj.stop.set)
            inj.epoch = epoch
            inj.started.set()
            seen: dict[int, list[tuple[float, tuple[float, ...]]]] = {a: [] for a in agents}
            subs = [tr.subscribe(RunKeys(run_id).tel(a), on_tel(a, seen[a])) for a in agents]
            await inj.run()
            t1 = max(t0, time.time() - epoch)
            if duration is not None:  # the loop ends a moment after the injection's stop
                t1 = min(t1, t0 + duration)
            await asyncio.sleep(TEL_GRACE)  # the rows of the window's last instants
            for sub in subs:
                sub.close()
        finally:
            tr.close()
        applied = {a: _applied(rows, t0, t1) for a, rows in seen.items()}
        return AdhocResult(inj.sent, sorted(agents), t0, t1, applied)

    def on_tel(a: int, into: list[tuple[float, tuple[float, ...]]]):
        def handler(key: str, payload: bytes, kind: str) -> None:
            if kind != "put":
                return
            try:
                msg = wire.decode_telemetry(keyring.open(key, payload), key_agent=a,
                                            dim=sc.signals.dim)
            except WireError:
                return  # not ours to judge: the supervisor counts what its agents dropped
            into.extend((r.t, tuple(r.d)) for r in msg.rows)
        return handler

    if not (math.isfinite(wait) and wait > 0):
        raise ScenarioError("--wait", wait, "a positive number of seconds")
    if duration is not None and not math.isfinite(duration):
        raise ScenarioError("--duration", duration, "a finite number of seconds")
    return asyncio.run(main())
