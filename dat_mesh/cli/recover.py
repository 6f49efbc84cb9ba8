"""``dat-mesh recover``: a run whose supervisor died, judged from its processes' segments; or a
recording cut short made readable again."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.errors import DatMeshError


def cmd_recover(a: argparse.Namespace) -> int:
    from dat_mesh.results.recorder import recover

    src = Path(a.recording)
    if _own_creds(src):
        from dat_mesh.net.security import forget_secrets

        for f in forget_secrets(src / "creds"):  # a killed supervisor's run left them
            print(f"removed {f}")
    if src.is_dir() and (src / "segments").is_dir() and not (src / "summary.json").exists():
        # a networked run whose supervisor died: judge it from its processes' records
        from dat_mesh.results.networked import rebuild_from_segments

        s = rebuild_from_segments(src)
        print(f"rebuilt {src} from its segments: {s['rounds']} rounds, verdict {s['verdict']} "
              f"(unverified: the run's secret went with its supervisor); recorded "
              f"{s['recorded_messages']} messages")
        return 0
    if src.is_dir():
        src = src / "recording.mcap"
    if not src.exists():
        raise DatMeshError(f"{src}: no such recording")
    dst = Path(a.out) if a.out else src.with_suffix(".recovered.mcap")
    n = recover(src, dst)
    print(f"recovered {n} messages from {src} into {dst}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    rc = sub.add_parser("recover", help="a run whose supervisor died: judge it from its "
                        "segments; or make a cut-short recording.mcap readable again")
    rc.add_argument("recording", help="a run directory, or a recording.mcap")
    rc.add_argument("--out", help="default: recording.recovered.mcap beside it")
    rc.set_defaults(func=cmd_recover)


def _own_creds(run_dir: Path) -> bool:
    """Whether ``run_dir/creds`` are credentials its run made for itself (its run.json says
    so): those a user made with `dat-mesh creds` are theirs, never deleted."""
    import json

    if not (run_dir / "creds").is_dir():
        return False
    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return False
    made = info.get("creds") if isinstance(info, dict) else None
    return (isinstance(made, str) and info.get("creds_made_by_run") is True
            and Path(made).resolve() == (run_dir / "creds").resolve())
