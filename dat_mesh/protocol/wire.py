"""The wire, as one namespace for the processes and engines: ``from dat_mesh.protocol import
wire`` then ``wire.Estimate``, ``wire.decode_estimate``, ``wire.DropCounter``...

What each name is lives in one module per concern: the message models
(:mod:`~dat_mesh.protocol.messages`), the msgpack codec and its hostile-first decoding
(:mod:`~dat_mesh.protocol.codec`), the size and unpack limits (:mod:`~dat_mesh.protocol.limits`),
the sequence guard, the drop counter and the drop reasons (:mod:`~dat_mesh.protocol.guard`), agent
hosts' block messages (:mod:`~dat_mesh.protocol.blocks`) and the hostile payloads of the fuzz
tests and benchmarks (:mod:`~dat_mesh.protocol.hostile`).
"""

from __future__ import annotations

from dat_mesh.protocol.blocks import (
    BLOCK_MAX_ROWS,
    HOST_TEL_FIELDS,
    decode_block,
    decode_host_telemetry,
    encode_block,
    encode_host_telemetry,
    host_tel_fields,
)
from dat_mesh.protocol.codec import (
    decode,
    decode_command,
    decode_control,
    decode_estimate,
    decode_host_status,
    decode_key,
    decode_meta,
    decode_status,
    decode_telemetry,
    encode,
    encode_control,
    encode_estimate,
)
from dat_mesh.protocol.guard import (
    CHECK_REASONS,
    DECODE_REASONS,
    DROP_REASONS,
    EXPECTED_REASONS,
    GUARD_REASONS,
    INC_JUMP,
    SEQ_JUMP,
    SEQ_PER_ROUND,
    DropCounter,
    SequenceGuard,
)
from dat_mesh.protocol.hostile import HostileCase, hostile_decode_bench, hostile_payloads, wire_microbench
from dat_mesh.protocol.limits import LIMITS, MAX_DIM, TEL_BATCH, TEL_MAX_ROWS, Limits
from dat_mesh.protocol.messages import (
    CTRL_SPAN_MAX,
    MAX_SUSPECTS,
    MODELS,
    VERSION,
    AgentId,
    AgentState,
    Command,
    CommandName,
    Control,
    Estimate,
    FreeValue,
    HaltCause,
    HostStatus,
    Message,
    Meta,
    Scalar,
    Status,
    Telemetry,
    TelemetryRow,
    start_epoch,
)

__all__ = [
    "BLOCK_MAX_ROWS", "CHECK_REASONS", "CTRL_SPAN_MAX", "DECODE_REASONS", "DROP_REASONS",
    "EXPECTED_REASONS", "GUARD_REASONS", "HOST_TEL_FIELDS", "INC_JUMP", "LIMITS", "MAX_DIM",
    "MAX_SUSPECTS", "MODELS", "SEQ_JUMP", "SEQ_PER_ROUND", "TEL_BATCH", "TEL_MAX_ROWS", "VERSION",
    "AgentId", "AgentState", "Command", "CommandName", "Control", "DropCounter", "Estimate",
    "FreeValue", "HaltCause", "HostStatus", "HostileCase", "Limits", "Message", "Meta", "Scalar",
    "SequenceGuard", "Status", "Telemetry", "TelemetryRow", "decode", "decode_block",
    "decode_command", "decode_control", "decode_estimate", "decode_host_status",
    "decode_host_telemetry", "decode_key", "decode_meta", "decode_status", "decode_telemetry",
    "encode", "encode_block", "encode_control", "encode_estimate", "encode_host_telemetry",
    "host_tel_fields", "hostile_decode_bench", "hostile_payloads", "start_epoch",
    "wire_microbench",
]
