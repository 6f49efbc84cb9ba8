"""What the network table's columns mean, in words: printed under the table and in
``dat-mesh run --help`` (which imports this module alone when it builds its parser, so that
``--help`` stays quick)."""

from __future__ import annotations

#: under the network table: what its two drop columns mean
FOOTNOTE = ("late/dup: copies of rounds already past or superseded, re-sends crossing on the "
            "wire (every healthy run has them; never applied). refused: drops that mean "
            "something (auth, window, jump, equivocation, oversize, ...: `dat-mesh run --help`).")
#: what each column of the network table counts (``dat-mesh run --help``)
LEGEND = (
    "late/dup: copies of rounds already past or superseded (re-sends crossing on the wire; "
    "every healthy run has them, never applied). refused: messages dropped for a reason "
    "that means something, by reason: auth (not sealed for this receiver in this run), "
    "window (a round or time far from the receiver's), jump (an absurd sequence or "
    "incarnation), equivocation (a second value for a round), oversize, schema, "
    "not_target, command, ahead, ... (docs/architecture.md, Messages). tel gaps: telemetry "
    "batches lost on the way to the supervisor.")
