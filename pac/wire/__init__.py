"""Wire protocol of the distributed deployment (docs/architecture.md §7, specified in
``docs/protocol.md``).

Key expressions live under ``pac/<vehicle>``; payloads are msgpack maps with string keys whose
``v`` field is :data:`PROTOCOL_VERSION`. One frozen msgspec struct per message; constructing
one validates every field (so a sender can never publish garbage) and ``encode()`` returns
bytes.
Each ``decode_<message>(payload, *, run=None, ...)`` validates strictly and raises
:class:`WireError` naming the bad field and (truncated) value. Types and ranges are checked
by msgspec (in C) against the message's struct; the rules a type cannot say (P
symmetric, a posterior summing to 1, distinct ids, no duplicate keys, ...) after it.
:func:`try_decode` is the never-raising form that services use on untrusted input, counting
rejections in a :class:`RejectCounter`.

The layer is pure: no zenoh, no I/O. Its modules, each importing only those above it here:

- ``rejects``: :class:`RejectReason`, :class:`WireError`, :class:`RejectCounter` (§8);
- ``ids``: the syntax of ids, run ids and parameter names (§4.3);
- ``keys``: the key builders and :func:`parse_key`, the roles, :data:`DEFAULT_VEHICLE` (§2, §7);
- ``codec``: the version and limits, the field types, :class:`~pac.wire.codec.WireMessage`
  (the base of the messages: validation of one built in code, ``encode()``) and
  :func:`~pac.wire.codec.decode_message`, its fast and general paths (§4, §5);
- ``messages``: the message structs and the rules a type cannot say (§6, §8);
- ``bounds``: :class:`Bounds` and :func:`check_bounds`, the ranges a service accepts (§4.5);
- ``decode``: ``decode_<message>``, :func:`decode_any`, :func:`try_decode` (§8);
- ``ticks``: the plant as the loop's only clock (§8.1), imported on its own as
  ``pac.wire.ticks``.

(§ are sections of docs/protocol.md.) This package re-exports the public names below, so
callers write ``from pac import wire`` and ``wire.Measurement``, ``wire.decode_measurement``;
the modules' private helpers are imported from their module.
"""

from pac.wire.bounds import Bounds, check_bounds
from pac.wire.codec import (
    MAX_DEPTH,
    MAX_ENTRIES,
    MAX_EPOCH,
    MAX_PAYLOAD_BYTES,
    MAX_STATES,
    MAX_THETA,
    MAX_TICK,
    MAX_VALUES,
    PROTOCOL_VERSION,
)
from pac.wire.decode import (
    DECODERS,
    check_decoded,
    decode_any,
    decode_bank,
    decode_fusion_control,
    decode_fusion_state,
    decode_heading_command,
    decode_many,
    decode_measurement,
    decode_probe,
    decode_ready,
    decode_truth,
    decode_worker_report,
    decode_worker_reports,
    try_decode,
    try_decode_replica,
)
from pac.wire.keys import (
    DEFAULT_VEHICLE,
    PROGRESS_PERIOD_S,
    ROLE_FUSION,
    ROLE_MONITOR,
    ROLE_PLANT,
    ROLE_RECORDER,
    ROLE_WORKER,
    KeyKind,
    ParsedKey,
    alive_expr,
    alive_key,
    fid_from_control_key,
    fid_from_state_key,
    fusion_bank_key,
    fusion_banks_expr,
    fusion_control_key,
    fusion_controls_expr,
    fusion_state_key,
    fusion_states_expr,
    heading_cmd_key,
    id_from_batch_key,
    measurement_key,
    parse_alive_key,
    parse_key,
    probe_key,
    progress_key,
    ready_expr,
    ready_key,
    run_info_key,
    slot_index,
    slot_key_id,
    truth_key,
    vehicle_expr,
    vehicle_prefix,
    wid_from_report_key,
    worker_batch_key,
    worker_batches_expr,
    worker_key_ids,
    worker_report_key,
    worker_reports_expr,
)
from pac.wire.messages import (
    MAX_BATCH,
    NEWCOMER_WAIT_S,
    Bank,
    BankMove,
    BankSlot,
    BankSnapshot,
    Covariance,
    FusionControl,
    FusionState,
    HeadingCommand,
    Measurement,
    Message,
    Probe,
    Ready,
    StateVector,
    Truth,
    WorkerReport,
    WorkerReports,
    bank_move,
    bank_slot,
    bank_snapshot,
    bank_state,
    batch_capacity,
    core_move,
    core_slot,
)
from pac.wire.rejects import RejectCounter, RejectReason, WireError

__all__ = [
    "DECODERS",
    "DEFAULT_VEHICLE",
    "MAX_BATCH",
    "MAX_DEPTH",
    "MAX_ENTRIES",
    "MAX_EPOCH",
    "MAX_PAYLOAD_BYTES",
    "MAX_STATES",
    "MAX_THETA",
    "MAX_TICK",
    "MAX_VALUES",
    "NEWCOMER_WAIT_S",
    "PROGRESS_PERIOD_S",
    "PROTOCOL_VERSION",
    "ROLE_FUSION",
    "ROLE_MONITOR",
    "ROLE_PLANT",
    "ROLE_RECORDER",
    "ROLE_WORKER",
    "Bank",
    "BankMove",
    "BankSlot",
    "BankSnapshot",
    "Bounds",
    "Covariance",
    "FusionControl",
    "FusionState",
    "HeadingCommand",
    "KeyKind",
    "Measurement",
    "Message",
    "ParsedKey",
    "Probe",
    "Ready",
    "RejectCounter",
    "RejectReason",
    "StateVector",
    "Truth",
    "WireError",
    "WorkerReport",
    "WorkerReports",
    "alive_expr",
    "alive_key",
    "bank_move",
    "bank_slot",
    "bank_snapshot",
    "bank_state",
    "batch_capacity",
    "check_bounds",
    "check_decoded",
    "core_move",
    "core_slot",
    "decode_any",
    "decode_bank",
    "decode_fusion_control",
    "decode_fusion_state",
    "decode_heading_command",
    "decode_many",
    "decode_measurement",
    "decode_probe",
    "decode_ready",
    "decode_truth",
    "decode_worker_report",
    "decode_worker_reports",
    "fid_from_control_key",
    "fid_from_state_key",
    "fusion_bank_key",
    "fusion_banks_expr",
    "fusion_control_key",
    "fusion_controls_expr",
    "fusion_state_key",
    "fusion_states_expr",
    "heading_cmd_key",
    "id_from_batch_key",
    "measurement_key",
    "parse_alive_key",
    "parse_key",
    "probe_key",
    "progress_key",
    "ready_expr",
    "ready_key",
    "run_info_key",
    "slot_index",
    "slot_key_id",
    "truth_key",
    "try_decode",
    "try_decode_replica",
    "vehicle_expr",
    "vehicle_prefix",
    "wid_from_report_key",
    "worker_batch_key",
    "worker_batches_expr",
    "worker_key_ids",
    "worker_report_key",
    "worker_reports_expr",
]
