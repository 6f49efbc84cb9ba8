"""Reading a live run's descriptor (``meta/run``) from the network.

Processes that join a run without its scenario file (an agent started by hand) or that attach
to a live run (``dat-mesh inject``) learn the scenario, the supervisor's overrides and the
start epoch from the metadata the supervisor publishes (re-published every 0.5 s until the
start and on every membership change), authenticated like every other message.
"""

from __future__ import annotations

import asyncio

from dat_mesh.errors import RuntimeFailure, WireError
from dat_mesh.net.transport import Transport
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INSECURE, Keyring
from dat_mesh.protocol.keyexpr import RunKeys


async def read_meta(tr: Transport, run: str, timeout: float, keyring: Keyring = INSECURE, *,
                    started: bool = False) -> wire.Meta:
    """The first authentic ``meta/run`` of ``run`` within ``timeout`` seconds; a clear error
    naming the key when no supervisor of that run answers. ``started``: the first that says
    the run's clock has started (its ``start`` is the epoch; a supervisor of an older version
    does not say, and is taken at its word)."""
    loop = asyncio.get_running_loop()
    got: asyncio.Future[wire.Meta] = loop.create_future()
    drops = wire.DropCounter("meta")
    seen = [0]  # metas of a run not started yet

    def on_meta(key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or got.done():
            return
        try:
            meta = wire.decode_meta(keyring.open(key, payload))
        except WireError as e:
            drops.drop_error(e, key)
            return
        if started and meta.info.get("started", True) is not True:
            seen[0] += 1  # the run is there, its clock is not yet
            return
        got.set_result(meta)

    key = RunKeys(run).meta("run")
    sub = tr.subscribe(key, on_meta)
    try:
        return await asyncio.wait_for(got, timeout)
    except TimeoutError:
        if seen[0]:
            raise RuntimeFailure(f"run {run!r} answered on {key} but its clock did not start "
                                 f"within {timeout:g} s (its agents are not all live yet?)") from None
        why = f" (dropped: {drops.as_dict()})" if drops.total else ""
        raise RuntimeFailure(f"no run answered: nothing authentic from run {run!r} on {key} "
                             f"within {timeout:g} s"
                             f"{why}; is the run live, and are --run-id, --router and "
                             "--identity those of its supervisor?") from None
    finally:
        sub.close()
