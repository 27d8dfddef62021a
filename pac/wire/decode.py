"""Decoding on the receiving side (docs/protocol.md §8): ``decode_<message>(payload, *, run=None,
...)`` for each message, which validates strictly and checks the receiver's expectations (its
run, the tick, the ids of the key the payload arrived on, its :class:`~pac.wire.bounds.Bounds`)
and raises :class:`~pac.wire.rejects.WireError` naming the bad field and (truncated) value;
:func:`decode_any` by the kind of key (docs/protocol.md §2); and :func:`try_decode`, the
never-raising form that services use on untrusted input, counting rejections in a
:class:`~pac.wire.rejects.RejectCounter`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Iterable, Mapping
from types import MappingProxyType
from typing import Any, Final

from pac.wire.bounds import Bounds, check_bounds
from pac.wire.codec import decode_message
from pac.wire.keys import KeyKind, ParsedKey, _parse_as, parse_key
from pac.wire.messages import (
    Bank,
    FusionControl,
    FusionState,
    HeadingCommand,
    M,
    Measurement,
    Message,
    Probe,
    Ready,
    Truth,
    WorkerReport,
    WorkerReports,
)
from pac.wire.rejects import RejectCounter, RejectReason, WireError, _fail

log = logging.getLogger("pac.wire")


def _expect(name: str, msg: Any, attr: str, expected: Any, reason: RejectReason) -> None:
    if expected is not None and getattr(msg, attr) != expected:
        raise _fail(f"{name}.{attr}", f"expected {expected!r}", getattr(msg, attr), reason)


def check_decoded(msg: M, run: str | None, k: int | None, bounds: Bounds | None,
                  epoch: int | None = None) -> M:
    """The checks every ``decode_<message>`` applies to the message it decoded, each argument
    given: its ``run`` (reason ``run``), ``epoch``, tick ``k`` (``mismatch``) and ``bounds``;
    ``msg`` itself, or WireError. Fusion applies them to each entry of a batch on its own
    (docs/protocol.md §6.3.1)."""
    if run is not None and getattr(msg, "run", None) not in (None, run):
        _expect(type(msg).__name__, msg, "run", run, RejectReason.RUN)
    if epoch is not None:
        _expect(type(msg).__name__, msg, "epoch", epoch, RejectReason.EPOCH)
    if k is not None:
        _expect(type(msg).__name__, msg, "k", k, RejectReason.MISMATCH)
    if bounds is not None:
        check_bounds(msg, bounds)
    return msg


def decode_measurement(payload: bytes, *, run: str | None = None, k: int | None = None,
                       bounds: Bounds | None = None,
        epoch: int | None = None) -> Measurement:
    """Decode and validate a :class:`Measurement`.

    Parameters
    ----------
    payload
        The received bytes.
    run
        If given, the message's run id must equal it (reason ``run``).
    epoch
        If given, the message's epoch must equal it (reason ``epoch``): a service passes the
        epoch of its clock (:mod:`pac.wire.ticks`) for whatever answers a measurement.
    k
        If given, the message's tick must equal it (reason ``mismatch``).
    bounds
        If given, every physical field must lie within it (reason ``range``); services pass
        their scenario's :meth:`Bounds.for_scenario`.

    Raises
    ------
    WireError
        Naming the first bad field and its value.
    """
    msg = decode_message(Measurement, payload)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_truth(payload: bytes, *, run: str | None = None, k: int | None = None,
                 bounds: Bounds | None = None,
        epoch: int | None = None) -> Truth:
    """Decode and validate a :class:`Truth`; see :func:`decode_measurement`."""
    msg = decode_message(Truth, payload)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_worker_report(payload: bytes, *, run: str | None = None, k: int | None = None,
                         wid: str | None = None, bounds: Bounds | None = None,
        epoch: int | None = None) -> WorkerReport:
    """Decode and validate a :class:`WorkerReport`.

    ``wid``, if given (the wid of the key it arrived on), must equal the payload's wid
    (reason ``mismatch``); otherwise see :func:`decode_measurement`.
    """
    msg = decode_message(WorkerReport, payload)
    _expect("WorkerReport", msg, "wid", wid, RejectReason.MISMATCH)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_worker_reports(payload: bytes, *, run: str | None = None, id: str | None = None,
                          bounds: Bounds | None = None,
                          epoch: int | None = None) -> WorkerReports:
    """Decode and validate a :class:`WorkerReports`.

    ``id``, if given (the id of the key it arrived on), must equal the payload's ``id``
    (reason ``mismatch``); ``run``, ``bounds`` and ``epoch``, if given, apply to every entry
    as :func:`decode_worker_report` applies them, the first entry at fault rejecting the
    batch (fusion checks the entries one by one instead: docs/protocol.md §6.3.1).
    """
    msg = decode_message(WorkerReports, payload)
    _expect("WorkerReports", msg, "id", id, RejectReason.MISMATCH)
    for rep in msg.reports:
        check_decoded(rep, run, None, bounds, epoch)
    return msg


def decode_fusion_control(payload: bytes, *, run: str | None = None, k: int | None = None,
                          fid: str | None = None,
                          bounds: Bounds | None = None,
        epoch: int | None = None) -> FusionControl:
    """Decode and validate a :class:`FusionControl`; ``fid`` as ``wid`` in
    :func:`decode_worker_report`."""
    msg = decode_message(FusionControl, payload)
    _expect("FusionControl", msg, "fid", fid, RejectReason.MISMATCH)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_fusion_state(payload: bytes, *, run: str | None = None, k: int | None = None,
                        fid: str | None = None, bounds: Bounds | None = None,
        epoch: int | None = None) -> FusionState:
    """Decode and validate a :class:`FusionState`; see :func:`decode_fusion_control`."""
    msg = decode_message(FusionState, payload)
    _expect("FusionState", msg, "fid", fid, RejectReason.MISMATCH)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_bank(payload: bytes, *, run: str | None = None, k: int | None = None,
                fid: str | None = None, bounds: Bounds | None = None,
        epoch: int | None = None) -> Bank:
    """Decode and validate a :class:`Bank`; see :func:`decode_fusion_control`."""
    msg = decode_message(Bank, payload)
    _expect("Bank", msg, "fid", fid, RejectReason.MISMATCH)
    return check_decoded(msg, run, k, bounds, epoch)


def decode_heading_command(payload: bytes, *, run: str | None = None,
                           bounds: Bounds | None = None) -> HeadingCommand:
    """Decode and validate a :class:`HeadingCommand`.

    A command without a ``run`` field is accepted whatever ``run`` is; one with a ``run``
    field must match it.
    """
    msg = decode_message(HeadingCommand, payload)
    return check_decoded(msg, run, None, bounds)


def decode_probe(payload: bytes, *, run: str | None = None,
        epoch: int | None = None) -> Probe:
    """Decode and validate a :class:`Probe`."""
    msg = decode_message(Probe, payload)
    return check_decoded(msg, run, None, None, epoch)


def decode_ready(payload: bytes, *, run: str | None = None, role: str | None = None,
                 id: str | None = None,
        epoch: int | None = None) -> Ready:
    """Decode and validate a :class:`Ready`; ``role`` and ``id``, if given (those of the key),
    must equal the payload's (reason ``mismatch``)."""
    msg = decode_message(Ready, payload)
    _expect("Ready", msg, "role", role, RejectReason.MISMATCH)
    _expect("Ready", msg, "id", id, RejectReason.MISMATCH)
    return check_decoded(msg, run, None, None, epoch)


DECODERS: Final[Mapping[KeyKind, Callable[..., Message]]] = MappingProxyType({
    KeyKind.MEASUREMENT: decode_measurement,
    KeyKind.PROGRESS: decode_measurement,
    KeyKind.TRUTH: decode_truth,
    KeyKind.HEADING_CMD: decode_heading_command,
    KeyKind.WORKER_REPORT: decode_worker_report,
    KeyKind.WORKER_REPORTS: decode_worker_reports,
    KeyKind.FUSION_CONTROL: decode_fusion_control,
    KeyKind.FUSION_STATE: decode_fusion_state,
    KeyKind.FUSION_BANK: decode_bank,
    KeyKind.PROBE: decode_probe,
    KeyKind.READY: decode_ready,
})
"""The decoder for the payload on each kind of key (alive keys carry no payload)."""


def decode_any(key: str, payload: bytes, *, run: str | None = None,
               parsed: ParsedKey | None = None) -> Message:
    """Decode a payload by the kind of key it arrived on (monitor, recorder); ``parsed`` is
    that key's :func:`parse_key`, if the caller has it already.

    The wid/fid of the key is checked against the payload's.
    """
    if parsed is None:
        parsed = parse_key(key)
    decoder = DECODERS.get(parsed.kind)
    if decoder is None:
        raise _fail("key", "key carries no message payload", key, RejectReason.KEY)
    if parsed.kind is KeyKind.WORKER_REPORT:
        return decoder(payload, run=run, wid=parsed.id)
    if parsed.kind is KeyKind.WORKER_REPORTS:
        return decoder(payload, run=run, id=parsed.id)
    if parsed.kind in (KeyKind.FUSION_CONTROL, KeyKind.FUSION_STATE, KeyKind.FUSION_BANK):
        return decoder(payload, run=run, fid=parsed.id)
    if parsed.kind is KeyKind.READY:
        return decoder(payload, run=run, role=parsed.role, id=parsed.id)
    return decoder(payload, run=run)


def try_decode(decoder: Callable[..., M], payload: bytes, counter: RejectCounter | None = None,
               /, **kwargs: Any) -> M | None:
    """``decoder(payload, **kwargs)``, or None (counted, logged at debug) if it is rejected.

    Never raises for a bad payload; a programming error (wrong keyword) still raises TypeError.
    """
    try:
        return decoder(payload, **kwargs)
    except WireError as exc:
        if counter is not None:
            counter.record(exc)
        log.debug("rejected payload (%s): %s", exc.reason.value, exc)
        return None


def try_decode_replica(decoder: Callable[..., M], key: str, payload: bytes,
                       counter: RejectCounter | None, /, *, run: str | None,
                       bounds: Bounds | None, replicas: Collection[str] | None,
                       epoch: int | None = None) -> M | None:
    """A fusion replica's control, state or bank as received on ``key``, or None (counted): the
    key's ``<fid>`` must equal the message's ``fid`` (``mismatch``) and be one of the run's
    ``replicas`` (``admission``; None admits any); its ``epoch``, if given, ``epoch``."""
    kind = (KeyKind.FUSION_CONTROL if decoder is decode_fusion_control
            else KeyKind.FUSION_BANK if decoder is decode_bank else KeyKind.FUSION_STATE)
    try:
        fid = _parse_as(key, kind).id
    except WireError as exc:
        if counter is not None:
            counter.record(exc)
        return None
    msg = try_decode(decoder, payload, counter, run=run, fid=fid, bounds=bounds,
                     epoch=epoch)
    if msg is not None and replicas is not None and fid not in replicas:
        if counter is not None:
            counter.record(WireError(f"{type(msg).__name__}.fid: {fid!r} is not a replica of "
                                     f"this run", reason=RejectReason.ADMISSION))
        return None
    return msg


def decode_many(decoder: Callable[..., M], payloads: Iterable[bytes],
                  counter: RejectCounter | None = None, /, **kwargs: Any) -> list[M]:
    """The accepted messages among ``payloads`` (rejections counted), in order."""
    out: list[M] = []
    for payload in payloads:
        msg = try_decode(decoder, payload, counter, **kwargs)
        if msg is not None:
            out.append(msg)
    return out
