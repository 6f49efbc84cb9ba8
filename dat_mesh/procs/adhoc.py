"""``dat-mesh inject``: attach to a live real-time run and inject into named agents."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dat_mesh.errors import RuntimeFailure, ScenarioError
from dat_mesh.net.security import identity_arg
from dat_mesh.protocol.identity import INJECT
from dat_mesh.spec.scenario import load_scenario, with_overrides

if TYPE_CHECKING:
    from dat_mesh.net.zconf import AgentMode


@dataclass(frozen=True)
class AdhocResult:
    """What ``dat-mesh inject`` sent: samples, to which agents, over which run times [s]."""

    sent: int
    agents: list[int]
    start: float
    stop: float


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
            await inj.run()
        finally:
            tr.close()
        return AdhocResult(inj.sent, sorted(agents), t0, max(t0, time.time() - epoch))

    if not (math.isfinite(wait) and wait > 0):
        raise ScenarioError("--wait", wait, "a positive number of seconds")
    if duration is not None and not math.isfinite(duration):
        raise ScenarioError("--duration", duration, "a finite number of seconds")
    return asyncio.run(main())
