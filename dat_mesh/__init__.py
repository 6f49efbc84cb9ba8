"""dat-mesh: robust distributed average tracking as networked processes over Zenoh.

The mathematics (graph algebra, signals, laws, observers, gains) lives in pure array
functions; the reference simulator and the agent processes call the same step function.

The Python API (:mod:`dat_mesh.api`) is here by name and imported on first use, so that
``import dat_mesh`` (every agent process does) loads nothing but this file::

    import dat_mesh
    r = dat_mesh.simulate("fig4", law={"alpha": 10.0})
    r.summary.tail_max_error, r.trajectory.x.shape   # (rounds, agents, components)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from dat_mesh.api import Phase, Result, Scenario, Summary, Trajectory, run, scenario_names, simulate

__all__ = ["Phase", "Result", "Scenario", "Summary", "Trajectory", "__version__", "run",
           "scenario_names", "simulate"]
_API = frozenset(__all__) - {"__version__"}


def __getattr__(name: str) -> Any:
    if name in _API:
        from dat_mesh import api

        return getattr(api, name)
    raise AttributeError(f"module 'dat_mesh' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
