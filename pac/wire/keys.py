"""Key expressions (docs/protocol.md §2, §7): the builders of every key and wildcard under
``pac/<vehicle>``, the roles of the liveliness tokens, and :func:`parse_key`, which takes a
concrete key apart (:class:`ParsedKey`) or refuses it (reason ``key``).

Every chunk a builder inserts is an id (docs/protocol.md §4.3, :mod:`pac.wire.ids`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Final

from pac.wire.ids import _check_id
from pac.wire.rejects import RejectReason, WireError, _fail

ROOT: Final = "pac"
DEFAULT_VEHICLE: Final = "auv0"

PROGRESS_PERIOD_S: Final = 0.01
"""The plant's progress key carries one measurement per this much wall time (every tick of a
real-time loop at up to 100 Hz)."""

# the roles of the liveliness tokens (docs/protocol.md §7) and of the answers to a probe
ROLE_PLANT: Final = "plant"
ROLE_WORKER: Final = "worker"
ROLE_FUSION: Final = "fusion"
ROLE_MONITOR: Final = "monitor"
ROLE_RECORDER: Final = "recorder"


def vehicle_prefix(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>``: the prefix of every key of one vehicle."""
    return f"{ROOT}/{_check_id('vehicle', vehicle)}"


def vehicle_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/**``: every key of one vehicle (monitor, recorder)."""
    return f"{vehicle_prefix(vehicle)}/**"


def measurement_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/measurement`` (plant -> all, :class:`Measurement`)."""
    return f"{vehicle_prefix(vehicle)}/plant/measurement"


def truth_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/truth`` (telemetry, :class:`Truth`)."""
    return f"{vehicle_prefix(vehicle)}/plant/truth"


def run_info_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/run``: the queryable of ``pac run`` that answers with the run id (and
    what an outside worker needs: docs/protocol.md §6.10)."""
    return f"{vehicle_prefix(vehicle)}/run"


def progress_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/progress`` (plant -> ``pac run``: a copy of the measurement, at
    most every :data:`PROGRESS_PERIOD_S` of wall time)."""
    return f"{vehicle_prefix(vehicle)}/plant/progress"


def heading_cmd_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/cmd/heading`` (operator -> plant, :class:`HeadingCommand`)."""
    return f"{vehicle_prefix(vehicle)}/cmd/heading"


def probe_key(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/plant/probe`` (plant -> all before tick 0, :class:`Probe`)."""
    return f"{vehicle_prefix(vehicle)}/plant/probe"


def ready_key(vehicle: str, role: str, id: str) -> str:
    """``pac/<vehicle>/ready/<role>/<id>`` (a worker's or replica's answer, :class:`Ready`)."""
    return f"{vehicle_prefix(vehicle)}/ready/{_check_id('role', role)}/{_check_id('id', id)}"


def ready_expr(vehicle: str = DEFAULT_VEHICLE, role: str | None = None) -> str:
    """``pac/<vehicle>/ready/**``, or ``pac/<vehicle>/ready/<role>/*`` for one role."""
    if role is None:
        return f"{vehicle_prefix(vehicle)}/ready/**"
    return f"{vehicle_prefix(vehicle)}/ready/{_check_id('role', role)}/*"


def worker_report_key(vehicle: str, wid: str) -> str:
    """``pac/<vehicle>/worker/<wid>/report`` (worker -> fusion, :class:`WorkerReport`)."""
    return f"{vehicle_prefix(vehicle)}/worker/{_check_id('wid', wid)}/report"


def worker_reports_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/worker/*/report``: every worker's report."""
    return f"{vehicle_prefix(vehicle)}/worker/*/report"


def worker_batch_key(vehicle: str, id: str) -> str:
    """``pac/<vehicle>/worker/<id>/reports`` (a worker process of several hypotheses ->
    fusion, :class:`WorkerReports`; ``<id>`` the process's first hypothesis)."""
    return f"{vehicle_prefix(vehicle)}/worker/{_check_id('id', id)}/reports"


def worker_batches_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/worker/*/reports``: every worker process's batch of reports."""
    return f"{vehicle_prefix(vehicle)}/worker/*/reports"


def fusion_control_key(vehicle: str, fid: str) -> str:
    """``pac/<vehicle>/fusion/<fid>/control`` (fusion -> plant, :class:`FusionControl`)."""
    return f"{vehicle_prefix(vehicle)}/fusion/{_check_id('fid', fid)}/control"


def fusion_controls_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/fusion/*/control``: every fusion replica's control."""
    return f"{vehicle_prefix(vehicle)}/fusion/*/control"


def fusion_state_key(vehicle: str, fid: str) -> str:
    """``pac/<vehicle>/fusion/<fid>/state`` (queryable, replies :class:`FusionState`)."""
    return f"{vehicle_prefix(vehicle)}/fusion/{_check_id('fid', fid)}/state"


def fusion_states_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/fusion/*/state``: query every fusion replica's state."""
    return f"{vehicle_prefix(vehicle)}/fusion/*/state"


def fusion_bank_key(vehicle: str, fid: str) -> str:
    """``pac/<vehicle>/fusion/<fid>/bank`` (fusion -> all, :class:`Bank`: a moving bank)."""
    return f"{vehicle_prefix(vehicle)}/fusion/{_check_id('fid', fid)}/bank"


def fusion_banks_expr(vehicle: str = DEFAULT_VEHICLE) -> str:
    """``pac/<vehicle>/fusion/*/bank``: every fusion replica's bank."""
    return f"{vehicle_prefix(vehicle)}/fusion/*/bank"


SLOT_PREFIX: Final = "s"


def slot_key_id(index: int) -> str:
    """``s<index>``: the id in a worker's keys when its keys carry its slot (a moving bank in
    the security profile, docs/protocol.md §6.9): ``index`` is the slot's index in the bank,
    the Bank's ``move.index``."""
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise _fail("slot", "expected an int >= 0", index, RejectReason.RANGE)
    return f"{SLOT_PREFIX}{index}"


def slot_index(key_id: str) -> int | None:
    """The slot index of a slot key id ``s<index>`` (:func:`slot_key_id`), None for any other
    id (``s01``, ``s-1``, ``j1``)."""
    digits = key_id[len(SLOT_PREFIX):] if key_id.startswith(SLOT_PREFIX) else ""
    if not digits.isascii() or not digits.isdigit() or (len(digits) > 1 and digits[0] == "0"):
        return None
    return int(digits)


def worker_key_ids(hypothesis_ids: Sequence[str], slots: bool) -> list[str]:
    """The ids in the bank's workers' keys: their hypothesis ids, or with ``slots`` (their keys
    carry the slot) ``s0``, ``s1``, ... in slot order."""
    return [slot_key_id(i) for i in range(len(hypothesis_ids))] if slots else list(hypothesis_ids)


def alive_key(vehicle: str, role: str, id: str) -> str:
    """``pac/<vehicle>/alive/<role>/<id>``: the liveliness token of one process."""
    return f"{vehicle_prefix(vehicle)}/alive/{_check_id('role', role)}/{_check_id('id', id)}"


def alive_expr(vehicle: str = DEFAULT_VEHICLE, role: str | None = None) -> str:
    """``pac/<vehicle>/alive/**``, or ``pac/<vehicle>/alive/<role>/*`` for one role."""
    if role is None:
        return f"{vehicle_prefix(vehicle)}/alive/**"
    return f"{vehicle_prefix(vehicle)}/alive/{_check_id('role', role)}/*"


class KeyKind(str, Enum):
    """What a concrete key addresses."""

    MEASUREMENT = "measurement"
    PROGRESS = "progress"
    TRUTH = "truth"
    HEADING_CMD = "heading_cmd"
    WORKER_REPORT = "worker_report"
    WORKER_REPORTS = "worker_reports"
    FUSION_CONTROL = "fusion_control"
    FUSION_STATE = "fusion_state"
    FUSION_BANK = "fusion_bank"
    ALIVE = "alive"
    PROBE = "probe"
    READY = "ready"


@dataclass(frozen=True)
class ParsedKey:
    """A concrete protocol key taken apart.

    ``id`` is the wid (worker report), the process id (a batch of reports, alive) or the fid
    (fusion control/state); ``role`` is set for alive keys only.
    """

    vehicle: str
    kind: KeyKind
    id: str | None = None
    role: str | None = None


_FUSION_KINDS: Final = {"control": KeyKind.FUSION_CONTROL, "state": KeyKind.FUSION_STATE,
                        "bank": KeyKind.FUSION_BANK}


def parse_key(key: str) -> ParsedKey:
    """Parse a concrete key of this protocol.

    Raises
    ------
    WireError
        (reason ``key``) if ``key`` is not one of the protocol's keys.
    """
    if not isinstance(key, str):
        raise _fail("key", "expected str", key, RejectReason.KEY)
    parts = key.split("/")
    try:
        if len(parts) < 3 or parts[0] != ROOT:
            raise ValueError
        vehicle = _check_id("vehicle", parts[1])
        rest = parts[2:]
        if rest == ["plant", "measurement"]:
            return ParsedKey(vehicle, KeyKind.MEASUREMENT)
        if rest == ["plant", "progress"]:
            return ParsedKey(vehicle, KeyKind.PROGRESS)
        if rest == ["plant", "truth"]:
            return ParsedKey(vehicle, KeyKind.TRUTH)
        if rest == ["plant", "probe"]:
            return ParsedKey(vehicle, KeyKind.PROBE)
        if rest == ["cmd", "heading"]:
            return ParsedKey(vehicle, KeyKind.HEADING_CMD)
        if len(rest) == 3 and rest[0] == "worker" and rest[2] == "report":
            return ParsedKey(vehicle, KeyKind.WORKER_REPORT, id=_check_id("wid", rest[1]))
        if len(rest) == 3 and rest[0] == "worker" and rest[2] == "reports":
            return ParsedKey(vehicle, KeyKind.WORKER_REPORTS, id=_check_id("id", rest[1]))
        if len(rest) == 3 and rest[0] == "fusion" and rest[2] in _FUSION_KINDS:
            return ParsedKey(vehicle, _FUSION_KINDS[rest[2]], id=_check_id("fid", rest[1]))
        if len(rest) == 3 and rest[0] in ("alive", "ready"):
            kind = KeyKind.ALIVE if rest[0] == "alive" else KeyKind.READY
            return ParsedKey(vehicle, kind, id=_check_id("id", rest[2]),
                             role=_check_id("role", rest[1]))
    except (ValueError, WireError):
        pass
    raise _fail("key", "not a pac protocol key", key, RejectReason.KEY)


def _parse_as(key: str, kind: KeyKind) -> ParsedKey:
    parsed = parse_key(key)
    if parsed.kind is not kind:
        raise _fail("key", f"expected a {kind.value} key", key, RejectReason.KEY)
    return parsed


def wid_from_report_key(key: str) -> str:
    """The wid in ``pac/<vehicle>/worker/<wid>/report``; WireError otherwise."""
    wid = _parse_as(key, KeyKind.WORKER_REPORT).id
    assert wid is not None
    return wid


def id_from_batch_key(key: str) -> str:
    """The process id in ``pac/<vehicle>/worker/<id>/reports``; WireError otherwise."""
    ident = _parse_as(key, KeyKind.WORKER_REPORTS).id
    assert ident is not None
    return ident


def fid_from_control_key(key: str) -> str:
    """The fid in ``pac/<vehicle>/fusion/<fid>/control``; WireError otherwise."""
    fid = _parse_as(key, KeyKind.FUSION_CONTROL).id
    assert fid is not None
    return fid


def fid_from_state_key(key: str) -> str:
    """The fid in ``pac/<vehicle>/fusion/<fid>/state``; WireError otherwise."""
    fid = _parse_as(key, KeyKind.FUSION_STATE).id
    assert fid is not None
    return fid


def parse_alive_key(key: str) -> tuple[str, str]:
    """``(role, id)`` of ``pac/<vehicle>/alive/<role>/<id>``; WireError otherwise."""
    parsed = _parse_as(key, KeyKind.ALIVE)
    assert parsed.role is not None and parsed.id is not None
    return parsed.role, parsed.id

