"""What a payload of each message kind may be: size caps and unpack limits, checked before
and while unpacking (see :mod:`dat_mesh.protocol.codec` for the order of the checks and what
hostile payloads cost), and the telemetry batch sizes both ends agree on."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

from dat_mesh.protocol.messages import CTRL_SPAN_MAX

#: Longest vector accepted when the caller does not say the run's dimension ``dim``.
MAX_DIM: Final = 1024
#: Telemetry rows an agent sends per message in lock-step (the supervisor's bound on how far
#: an agent's rows can run ahead counts two batches in flight).
TEL_BATCH: Final = 200
#: Most rows in one Telemetry batch: 5x the agents' batch.
TEL_MAX_ROWS: Final = 1024
#: Longest bin / ext value: no field is binary, so these only need to reach ``schema``.
MAX_BIN: Final = 64


@dataclass(frozen=True, slots=True)
class Limits:
    """What a payload of one message kind may be, checked before and while unpacking.

    ``max_bytes(dim) = min(base_bytes + dim_bytes * dim, ceiling)``, with ``dim`` = :data:`MAX_DIM`
    when the caller does not know it; ``max_str``, ``max_array`` and ``max_map`` go to
    ``msgpack.unpackb`` (a longer string, array or map is refused from its header, before
    anything is allocated).
    """

    base_bytes: int
    dim_bytes: int
    ceiling: int
    max_str: int
    max_array: int
    max_map: int

    def max_bytes(self, dim: int | None) -> int:
        return min(self.base_bytes + self.dim_bytes * (MAX_DIM if dim is None else dim), self.ceiling)

    def unpack_kwargs(self) -> dict[str, Any]:
        return {
            "raw": False,
            "use_list": True,
            "strict_map_key": True,
            "max_str_len": self.max_str,
            "max_bin_len": MAX_BIN,
            "max_array_len": self.max_array,
            "max_map_len": self.max_map,
            "max_ext_len": MAX_BIN,
        }


KiB: Final = 1024
FIELD_STR: Final = 16  # est, ctrl, tel: the only strings are field names ("deltahat", "valid_for")
FIELD_MAP: Final = 16  # est, ctrl, a tel row: at most 11 fields
#: Per kind. Real sizes (p = dimension): est 39 + 9p bytes at most 74 + 9p (57 B for p = 2),
#: with the real-time ``xdot`` 45 + 18p at most 80 + 18p;
#: ctrl 95 B for p = 2; a 200-row telemetry batch ~190 B per row for p = 2 (35-39 KB);
#: the scenario files are ~1 KB of TOML; status and commands a few hundred bytes.
LIMITS: Final[dict[str, Limits]] = {
    "est": Limits(256, 24, 64 * 1024 * KiB, max_str=FIELD_STR, max_array=MAX_DIM, max_map=FIELD_MAP),
    "ctrl": Limits(512, 16 * CTRL_SPAN_MAX, 64 * 1024 * KiB, max_str=FIELD_STR, max_array=MAX_DIM,
                   max_map=FIELD_MAP),
    "tel": Limits(
        256 + 512 * TEL_MAX_ROWS,  # row keys, k, t and up to ~150 neighbour ids
        8 * 16 * TEL_MAX_ROWS,  # 8 vectors of <= 16 B per component
        4096 * KiB,
        max_str=FIELD_STR,
        max_array=max(TEL_MAX_ROWS, MAX_DIM),
        max_map=FIELD_MAP,
    ),
    "cmd": Limits(16 * KiB, 0, 16 * KiB, max_str=1024, max_array=1024, max_map=64),
    # the scenario's text (a 10,000-agent graph written out edge by edge: 270 KB) and the live
    # agents' ids (up to 32,768); the size cap bounds what a hostile meta costs to unpack
    "meta": Limits(1024 * KiB, 0, 1024 * KiB, max_str=1024 * KiB, max_array=32_768, max_map=256),
    "status": Limits(32 * KiB, 0, 32 * KiB, max_str=8 * KiB, max_array=64, max_map=64),
    # a host's status lists the agents of its block that are out (left): up to a whole block
    "hstatus": Limits(256 * KiB, 0, 256 * KiB, max_str=8 * KiB, max_array=16_384, max_map=64),
}
