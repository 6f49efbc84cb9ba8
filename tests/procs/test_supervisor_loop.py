"""The supervisor's asyncio loop (no processes): the drills' loop ends with the running phase."""

from __future__ import annotations

import asyncio

from dat_mesh.procs.supervisor import RunOptions, Supervisor
from tests.conftest import ROOT, scenario


def test_the_drills_loop_ends_with_the_running_phase_even_when_a_cancel_is_swallowed(tmp_path):
    """On Python 3.11 asyncio.wait_for (the drills' nap) swallows a cancel that comes as the
    event it waits for is set; the drills' loop then went on for ever, and a real-time crash
    drill's run hung after its end, its agents all gone. The loop also stops on the flag the
    end of the running phase sets; here every nap swallows the cancel."""
    path = ROOT / "scenarios" / "fig6_crash_rt.toml"
    sup = Supervisor(scenario("fig6_crash_rt"), RunOptions(scenario_path=path, out=tmp_path),
                     path.read_text())

    naps = 0

    async def swallowing_nap(timeout: float) -> None:
        nonlocal naps
        naps += 1
        if naps > 300:  # bounded: without the flag the loop would go on for ever
            raise RuntimeError("the drills' loop did not end")
        try:
            await asyncio.sleep(min(timeout, 0.01))
        except asyncio.CancelledError:
            pass  # what wait_for does when its future completed at the same moment

    sup._nap = swallowing_nap  # type: ignore[method-assign]

    async def main() -> None:
        drills = asyncio.ensure_future(sup.enact_events())
        await asyncio.sleep(0.05)
        sup._drills_over = True  # what _watch does at the end of the running phase
        drills.cancel()
        await asyncio.wait({drills}, timeout=10.0)
        assert drills.done()
        if not drills.cancelled():
            assert drills.exception() is None, drills.exception()
        assert naps < 300, naps

    asyncio.run(main())


def test_a_cancel_that_comes_as_the_nap_is_woken_ends_the_nap(tmp_path):
    """The nap itself lets a cancel through when the event it waits for is set in the same
    turn of the loop (asyncio.wait_for on Python 3.11 returned normally there)."""
    path = ROOT / "scenarios" / "fig4_ad_dat.toml"
    sup = Supervisor(scenario("fig4_ad_dat"), RunOptions(scenario_path=path, out=tmp_path),
                     path.read_text())

    async def main() -> int:
        swallowed = 0
        for _ in range(200):
            nap = asyncio.ensure_future(sup._nap(1.0))
            await asyncio.sleep(0)  # the nap waits
            sup.wake.set()
            await asyncio.sleep(0)  # the event's waiter is done, the nap not yet resumed
            nap.cancel()
            try:
                await nap
            except asyncio.CancelledError:
                continue
            swallowed += 1
        return swallowed

    assert asyncio.run(main()) == 0
