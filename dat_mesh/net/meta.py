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


async def read_meta(tr: Transport, run: str, timeout: float, keyring: Keyring = INSECURE) -> wire.Meta:
    """The first authentic ``meta/run`` of ``run`` within ``timeout`` seconds; a clear error
    naming the key when no supervisor of that run answers."""
    loop = asyncio.get_running_loop()
    got: asyncio.Future[wire.Meta] = loop.create_future()
    drops = wire.DropCounter("meta")

    def on_meta(key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or got.done():
            return
        try:
            got.set_result(wire.decode_meta(keyring.open(key, payload)))
        except WireError as e:
            drops.drop_error(e, key)

    key = RunKeys(run).meta("run")
    sub = tr.subscribe(key, on_meta)
    try:
        return await asyncio.wait_for(got, timeout)
    except TimeoutError:
        why = f" (dropped: {drops.as_dict()})" if drops.total else ""
        raise RuntimeFailure(f"no run answered: nothing authentic from run {run!r} on {key} "
                             f"within {timeout:g} s"
                             f"{why}; is the run live, and are --run-id, --router and "
                             "--identity those of its supervisor?") from None
    finally:
        sub.close()
