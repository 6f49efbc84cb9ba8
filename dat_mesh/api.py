"""The Python API: load a scenario, simulate it or run it as networked processes, and get a
typed result (the summary, the trajectory as arrays, the run directory).

    import dat_mesh

    sc = dat_mesh.Scenario.load("fig4", law={"alpha": 10.0})
    r = dat_mesh.simulate(sc)                    # the in-process reference simulator
    r.summary.tail_max_error, r.trajectory.x     # a float; x as (rounds, agents, components)
    net = dat_mesh.run("fig4", duration=1.0)     # router + agents + injector, as ``dat-mesh run``

The command line is a thin layer over these functions: ``dat-mesh simulate`` and ``dat-mesh
run`` take the same options as :func:`simulate` and :func:`run`, print the summary's tables
and warnings, and render the report. Warnings (an unstable step, events past the horizon, a
diverged error, a real-time run that fell behind) are in ``summary.warnings`` and are issued
as :class:`~dat_mesh.errors.DatMeshWarning` unless a ``warn`` callback takes them.
"""

from __future__ import annotations

import time
import warnings as _warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dat_mesh.errors import DatMeshError, DatMeshWarning
from dat_mesh.spec.scenario import Scenario

if TYPE_CHECKING:
    from dat_mesh.sim.simulator import Record

ScenarioLike = Scenario | str | Path
Warn = Callable[[str], None]
Progress = Callable[[int, int], None]

#: the per-agent quantities of a trajectory, each (rounds, agents, components)
VECTORS = ("x", "z", "phi", "target", "u", "d", "dhat", "deltahat", "xhat", "pos")


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class Phase:
    """One phase of a run (between membership or injection events), as summary.json has it."""

    start: float
    end: float
    live: tuple[int, ...]
    components: tuple[tuple[int, ...], ...]
    settling_time: float | None
    tail_max_error: float
    verdict: str  # "track" or "fail": the phase's own, before the scenario's expectation
    split: bool

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Phase:
        return cls(float(d["start"]), float(d["end"]), tuple(d["live"]),
                   tuple(tuple(c) for c in d["components"]), _num(d.get("settling_time")),
                   _nan(d.get("tail_max_error")), str(d["verdict"]), bool(d.get("split", False)))


@dataclass(frozen=True)
class Summary:
    """The verdict and the figures of a run: the fields every run has, typed; ``raw`` holds
    all of summary.json (a networked run's messages, drops, lateness, security...)."""

    scenario: str
    mode: Literal["simulate", "run"]
    clock: str
    law: str
    agents: int
    dt: float
    duration: float
    rounds: int
    tail_window: tuple[float, float]
    tail_max_error: float  # NaN when the tail holds no finite error
    error_bound: float
    settling_time: float | None
    expected: str  # "track" or "fail"
    tracked: bool  # summary.json's "converged"
    verdict: str  # "pass", "fail" (tracked as expected or not) or "interrupted" (stopped early)
    outcome: str  # the verdict in words
    wall_seconds: float | None
    rounds_per_second: float | None
    phases: tuple[Phase, ...]
    warnings: tuple[str, ...]
    interrupted: bool
    max_abs_diff_x: float | None  # run: the largest |x - x_sim| over the run (0 in lock-step)
    raw: Mapping[str, Any] = field(repr=False)

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Summary:
        a, b = d["tail_window"]
        sim = d.get("simulator") or {}
        return cls(
            scenario=str(d["scenario"]), mode=d["mode"], clock=str(d["clock"]),
            law=str(d.get("law")), agents=int(d["agents"]), dt=float(d["dt"]),
            duration=float(d["duration"]), rounds=int(d["rounds"]),
            tail_window=(float(a), float(b)), tail_max_error=_nan(d.get("tail_max_error")),
            error_bound=float(d["error_bound"]), settling_time=_num(d.get("settling_time")),
            expected=str(d["expected"]), tracked=bool(d["converged"]), verdict=str(d["verdict"]),
            outcome=str(d.get("outcome", "")), wall_seconds=_num(d.get("wall_seconds")),
            rounds_per_second=_num(d.get("rounds_per_second")),
            phases=tuple(Phase.from_dict(p) for p in d.get("phases") or []),
            warnings=tuple(d.get("warnings") or ()), interrupted=bool(d.get("interrupted", False)),
            max_abs_diff_x=_num(sim.get("max_abs_diff_x")), raw=dict(d))


def _num(v: Any) -> float | None:
    return None if v is None else float(v)


def _nan(v: Any) -> float:
    return float("nan") if v is None else float(v)


@dataclass(frozen=True)
class Trajectory:
    """The recorded rounds as arrays: ``t`` and ``rounds`` (R,), ``agents`` (N,) the agent ids,
    ``live`` and ``running`` (R, N), ``err`` (R, N) the tracking error |x_i - centroid|_inf,
    and per quantity (R, N, p): ``x``, ``z``, ``phi``, ``target`` (the centroid agent i
    tracks), ``u``, ``d``, and where the law has them ``dhat`` (AD-DAT), ``deltahat`` and
    ``xhat`` (AA-DAT), ``pos`` (formations). A value a networked run did not record is NaN."""

    t: np.ndarray
    rounds: np.ndarray
    agents: np.ndarray
    live: np.ndarray
    running: np.ndarray
    err: np.ndarray
    vectors: Mapping[str, np.ndarray]

    def __getattr__(self, name: str) -> np.ndarray:
        vectors = self.__dict__.get("vectors", {})
        if name in vectors:
            return vectors[name]
        if name in VECTORS:
            raise AttributeError(f"this run has no {name!r} (its law records "
                                 f"{', '.join(vectors)})")
        raise AttributeError(name)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(rounds, agents, components)."""
        R, N, p = self.vectors["x"].shape
        return R, N, p

    @classmethod
    def from_columns(cls, cols: Mapping[str, np.ndarray]) -> Trajectory:
        """From the long form of trajectory.csv (one row per agent per recorded round)."""
        rounds, ri = np.unique(cols["round"].astype(np.int64), return_inverse=True)
        agents, ai = np.unique(cols["agent"].astype(np.int64), return_inverse=True)
        R, N = rounds.size, agents.size

        def grid(col: np.ndarray) -> np.ndarray:
            out = np.full((R, N), np.nan)
            out[ri, ai] = col
            return out

        t = np.full(R, np.nan)
        t[ri] = cols["t"]
        vectors = {}
        for name in VECTORS:
            comps = sorted(int(k.rsplit("_", 1)[1]) for k in cols if k.startswith(f"{name}_")
                           and k.rsplit("_", 1)[1].isdigit() and k.rsplit("_", 1)[0] == name)
            if comps:
                vectors[name] = np.stack([grid(cols[f"{name}_{k}"]) for k in comps], axis=-1)
        return cls(t=t, rounds=rounds, agents=agents, live=grid(cols["live"]) == 1,
                   running=grid(cols["running"]) == 1, err=grid(cols["err"]), vectors=vectors)

    @classmethod
    def from_record(cls, rec: Record, offsets: np.ndarray | None) -> Trajectory:
        """From the simulator's record (no round trip through text)."""
        vectors = {"x": rec.x, "z": rec.z, "phi": rec.phi, "target": rec.target(), "u": rec.u,
                   "d": rec.d}
        if rec.est is not None:
            vectors["deltahat" if rec.xhat is not None else "dhat"] = rec.est
        if rec.xhat is not None:
            vectors["xhat"] = rec.xhat
        if offsets is not None and np.any(offsets):
            vectors["pos"] = rec.x + offsets[None]
        return cls(t=rec.t, rounds=rec.rounds, agents=np.arange(1, rec.x.shape[1] + 1),
                   live=rec.live, running=rec.running, err=rec.error(), vectors=vectors)

    def columns(self) -> dict[str, np.ndarray]:
        """The long form, as trajectory.csv has it: one row per agent per recorded round."""
        R, N = self.live.shape
        cols: dict[str, np.ndarray] = {"round": np.repeat(self.rounds, N), "t": np.repeat(self.t, N),
                                       "agent": np.tile(self.agents, R),
                                       "live": self.live.reshape(-1), "running": self.running.reshape(-1),
                                       "err": self.err.reshape(-1)}
        for name, a in self.vectors.items():
            for k in range(a.shape[2]):
                cols[f"{name}_{k}"] = a[:, :, k].reshape(-1)
        return cols


@dataclass(frozen=True)
class Result:
    """A finished run: the scenario as run, its summary, its trajectory and where it was
    written (None: a simulation kept in memory)."""

    scenario: Scenario
    summary: Summary
    trajectory: Trajectory
    dir: Path | None

    def to_pandas(self) -> Any:
        """The trajectory's long form as a ``pandas.DataFrame`` (the columns of
        trajectory.csv); pandas is optional (``pip install dat-mesh[frames]``)."""
        pd = _optional("pandas", "to_pandas")
        return pd.DataFrame(self.trajectory.columns())

    def to_xarray(self) -> Any:
        """The trajectory as an ``xarray.Dataset`` over (round, agent, component), ``t`` a
        coordinate of round and the summary's scalars as attributes; xarray is optional."""
        xr = _optional("xarray", "to_xarray")
        tr = self.trajectory
        data: dict[str, Any] = {name: (("round", "agent", "component"), a)
                                for name, a in tr.vectors.items()}
        data.update(live=(("round", "agent"), tr.live), running=(("round", "agent"), tr.running),
                    err=(("round", "agent"), tr.err))
        p = tr.vectors["x"].shape[2]
        attrs = {k: v for k, v in self.summary.raw.items()
                 if isinstance(v, int | float | str | bool) and v is not None}
        return xr.Dataset(data, coords={"round": tr.rounds, "agent": tr.agents,
                                        "component": np.arange(p), "t": ("round", tr.t)},
                          attrs=attrs)


def _optional(module: str, what: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise DatMeshError(f"Result.{what}() needs {module}, which is not installed here "
                           f"(pip install {module}, or dat-mesh[frames]); the arrays are in "
                           "result.trajectory") from e


# ------------------------------------------------------------------ running
def _scenario(scenario: ScenarioLike, overrides: Mapping[str, Any]) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario.replace(**overrides) if overrides else scenario
    return Scenario.load(scenario, **overrides)


def _warner(warn: Warn | None) -> Warn:
    if warn is not None:
        return warn
    return lambda line: _warnings.warn(line, DatMeshWarning, stacklevel=3)


def _after(sc: Scenario, summary: dict, before: list[str], warn: Warn) -> None:
    """The warnings about a finished run, with ``before``, into ``summary["warnings"]``."""
    from dat_mesh.spec.checks import behind_warnings, error_warnings, late_event_warnings

    after = (error_warnings(sc, summary) + behind_warnings(sc, summary)
             + late_event_warnings(sc, summary))
    summary["warnings"] = before + after
    for line in after:
        warn(line)


def _before(sc: Scenario, warn: Warn) -> list[str]:
    from dat_mesh.spec.checks import scenario_warnings

    lines = scenario_warnings(sc)
    for line in lines:
        warn(line)
    return lines


def _timing(overrides: dict[str, Any], duration: float | None, clock: str | None) -> None:
    import math

    if duration is not None:
        if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
            raise DatMeshError(f"duration = {duration!r}: expected a positive, finite number "
                               "of seconds")
        overrides["run.duration"] = float(duration)
    if clock is not None:
        overrides["run.clock"] = clock


def simulate(scenario: ScenarioLike, *, out: str | Path | None = None,
             duration: float | None = None, progress: Progress | None = None,
             warn: Warn | None = None, **overrides: Any) -> Result:
    """Run ``scenario`` (a :class:`Scenario`, a shipped scenario's name or a TOML file) in the
    in-process reference simulator, with ``overrides`` as :meth:`Scenario.load` takes them
    (``law={"alpha": 10}``, ``**{"run.duration": 5}``; ``duration`` is ``run.duration``). With
    ``out``, writes summary.json and trajectory.csv there (``dat-mesh simulate``'s run
    directory); without, nothing is written."""
    from dat_mesh.results import output
    from dat_mesh.results.runs import check_recording_size, summarize
    from dat_mesh.sim.simulator import simulate as simulate_record

    overrides = dict(overrides)
    _timing(overrides, duration, None)
    sc = _scenario(scenario, overrides)
    warn = _warner(warn)
    check_recording_size(sc)
    before = _before(sc, warn)
    t0 = time.perf_counter()
    rec = simulate_record(sc, progress=progress)
    summary = summarize(sc, rec, mode="simulate", wall=time.perf_counter() - t0)
    _after(sc, summary, before, warn)
    d = Path(out) if out is not None else None
    if d is not None:
        d.mkdir(parents=True, exist_ok=True)
        output.write_summary(d / "summary.json", summary)
        output.write_trajectory(d / "trajectory.csv", rec, sc.offsets())
    # the summary as summary.json holds it (NaN as null), whether written or not
    return Result(sc, Summary.from_dict(output.clean(summary)),
                  Trajectory.from_record(rec, sc.offsets()), d)


#: lock-step rounds per second of a six-agent networked run on two cores: 730 quiet (measured:
#: `make demo` from a fresh clone, 30,000 rounds at 732 rounds/s; 470-560 on other quiet days),
#: 90 with the cores shared (Fig. 4, 3,000 rounds, 93.6 rounds/s at a load average of 8.6),
#: and the processes' start-up [s] (3-8): the wall-time forecast of :func:`run_forecast`
LOCKSTEP_RATE = (90.0, 730.0)
START_UP_S = (3.0, 8.0)
#: a forecast whose longer end is this long [s] is said before the run starts (a 1 s Fig. 4
#: run, 4-19 s, is not; a 3 s one, 7-41 s, is)
FORECAST_AT_S = 20.0


def run_forecast(sc: Scenario) -> tuple[float, float]:
    """The wall time a networked run of ``sc`` takes, as a (low, high) range [s]: real time
    takes its duration, lock-step its rounds at the measured rates; both the start-up."""
    if sc.run.clock == "real-time":
        return sc.run.duration + START_UP_S[0], sc.run.duration + START_UP_S[1] + 4.0
    scale = max(1.0, sc.network.agents / 6.0) if sc.run.hosts is None else 1.0
    return (sc.n_rounds / LOCKSTEP_RATE[1] * scale + START_UP_S[0],
            sc.n_rounds / LOCKSTEP_RATE[0] * scale + START_UP_S[1])


def forecast_note(sc: Scenario) -> str | None:
    """One sentence about a long run's wall time before it starts; None for a short one."""
    lo, hi = run_forecast(sc)
    if hi < FORECAST_AT_S:
        return None
    what = (f"{sc.run.duration:g} s of real time" if sc.run.clock == "real-time" else
            f"{sc.n_rounds:,} lock-step rounds at {LOCKSTEP_RATE[0]:.0f}-{LOCKSTEP_RATE[1]:.0f} "
            "rounds/s: six agents on two cores, busy to quiet")
    same = ("; `dat-mesh simulate` computes the same numbers in-process within seconds"
            if sc.run.clock == "lock-step" else "")
    return (f"this networked run takes about {lo:.0f}-{hi:.0f} s of wall time ({what}, and "
            f"{START_UP_S[0]:.0f}-{START_UP_S[1]:.0f} s to start its processes){same}")


def run(scenario: ScenarioLike, *, out: str | Path | None = None,
        duration: float | None = None, clock: Literal["lock-step", "real-time"] | None = None,
        router: str | None = None, port: int | None = None,
        mode: Literal["peer", "client"] = "peer", attach: bool = False,
        run_id: str | None = None, zenoh_config: str | Path | None = None,
        creds: str | Path | None = None, identity: str | Path | None = None,
        insecure: bool = False, live: int | None = None, live_timeout: float = 120.0,
        netns: bool = False, fork: bool = True, progress: bool = False,
        warn: Warn | None = None, notify: Callable[[str], None] | None = None,
        **overrides: Any) -> Result:
    """Run ``scenario`` as networked processes over Zenoh (``dat-mesh run``, the same options):
    an embedded router (``port`` pins it; ``router`` names an external one), one process per
    agent, the injector, the supervisor's recording and verdict. ``out`` defaults to
    ``runs/<name>-<time>``; the result's trajectory is read back from its trajectory.csv.
    ``notify`` gets what the run says before it starts (its wall-time forecast; the
    endpoint is printed by the supervisor). Raises DatMeshError when the run cannot start."""
    from dat_mesh.procs.supervisor import RunOptions, run_networked
    from dat_mesh.results import output
    from dat_mesh.results.runs import check_recording_size
    from dat_mesh.spec.catalog import resolve
    from dat_mesh.spec.scenario import dumps_toml

    # the processes take the overrides as JSON on their command lines: numpy's scalars and
    # arrays (a sweep's values) as the plain numbers and lists they stand for
    ov = {k: _plain(v) for k, v in overrides.items()}
    _timing(ov, duration, clock)
    sc = _scenario(scenario, ov)  # fail fast, before any process starts
    check_recording_size(sc)  # the supervisor also runs the simulator as its oracle
    warn = _warner(warn)
    if insecure and (creds or identity):
        raise DatMeshError("--insecure (insecure=True) excludes --creds and --identity")
    if creds and identity:
        raise DatMeshError("--creds (every identity) or --identity (the supervisor's), not both")
    d = Path(out) if out is not None else default_out(sc.name)
    if isinstance(scenario, Scenario):
        # built in code: the processes read it from a file, as they read any scenario
        d.mkdir(parents=True, exist_ok=True)
        path, ov = d / "scenario.toml", {}
        path.write_text(dumps_toml(sc))
    else:
        path = resolve(scenario)
    if creds and not run_id:
        from dat_mesh.net.security import RunCredentials

        run_id = RunCredentials.load(Path(creds)).run  # the credentials name their run
    before = _before(sc, warn)
    note = forecast_note(sc)
    if note is not None and notify is not None:
        notify(note)
    opts = RunOptions(scenario_path=path, out=d, router=router, mode=mode, spawn=not attach,
                      run_id=run_id, zenoh_config=str(zenoh_config) if zenoh_config else None,
                      progress=progress, overrides=ov, live_timeout=live_timeout,
                      insecure=insecure, creds=Path(creds) if creds else None,
                      identity=Path(identity) if identity else None, live=live, netns=netns,
                      fork=fork, port=port)
    summary = run_networked(opts)
    _after(sc, summary, before, warn)
    if (d / "summary.json").exists():
        output.write_summary(d / "summary.json", summary)
    traj = d / "trajectory.csv"
    if not traj.exists():
        raise DatMeshError(f"{d}: the run wrote no trajectory.csv (see {d / 'logs'})")
    return Result(sc, Summary.from_dict(output.clean(summary)),
                  Trajectory.from_columns(output.read_trajectory(traj)), d)


def _plain(v: Any) -> Any:
    """An override value as JSON holds it: numpy scalars and arrays, tuples and mappings
    made plain Python, recursively."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def default_out(name: str) -> Path:
    """``runs/<name>-<time>``: a run directory nobody asked to name."""
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def scenario_names() -> list[str]:
    """The shipped scenarios' short names (``fig4``, ...), as ``dat-mesh scenarios`` lists them."""
    from dat_mesh.spec.catalog import shipped

    return [e.short for e in shipped()]


__all__ = ["Phase", "Result", "Scenario", "Summary", "Trajectory", "forecast_note", "run",
           "run_forecast", "scenario_names", "simulate"]
