"""``dat-mesh export``: a run's recording rewritten (an older msgpack one, for Foxglove)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.errors import DatMeshError


def cmd_export(a: argparse.Namespace) -> int:
    from dat_mesh.results.recorder import export_foxglove

    if not a.foxglove:
        raise DatMeshError("export: say which form: --foxglove (the only one so far)")
    src = Path(a.run)
    if src.is_dir():
        src = src / "recording.mcap"
    if not src.exists():
        raise DatMeshError(f"{src}: no such recording")
    dst = Path(a.out) if a.out else src.with_name("recording.foxglove.mcap")
    n = export_foxglove(src, dst)
    print(f"wrote {n} messages and the derived channels from {src} into {dst} (open it in Foxglove)")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("export", help="convert a run's recording (e.g. an older msgpack one)")
    ex.add_argument("run", help="a run directory or a recording.mcap")
    ex.add_argument("--foxglove", action="store_true",
                    help="JSON messages, a schema per channel and the derived channels")
    ex.add_argument("--out", help="default: recording.foxglove.mcap beside the recording")
    ex.set_defaults(func=cmd_export)
