"""The loop as Foxglove sees it (docs/foxglove.md): every channel JSON (message encoding
``json``) under a JSON Schema (schema encoding ``jsonschema``), the same for a recording
(:mod:`pac.observe.recording`) and for the live server (``pac foxglove``).

:class:`LoopChannels` turns what an observer receives, ``(receive time, key, payload)`` samples
and liveliness events, into :class:`Out` messages on these channels (``kind`` is the channel
metadata's):

* ``sample``: each protocol message on its own key (``pac/<vehicle>/plant/measurement``, ...),
  its wire form as JSON under the schema ``pac.<Message>`` generated from the message's msgspec
  wire struct (:func:`message_schema`); a 3x3 matrix (``P``) is flattened row-major;
* ``liveliness``: a token appearing or vanishing, on the token's key: ``{"alive": bool}``;
* ``rejected``: a payload or key the protocol refuses, on ``/pac/rejected``: the key, the
  reason and error of docs/protocol.md §8 and the payload in base64 (a recording is evidence);
* ``derived``: one topic per quantity to plot, in the units of the protocol:

  ====================== ========================================================== =========
  topic                  fields                                                     from
  ====================== ========================================================== =========
  /pac/posterior         one per hypothesis id: p_i(k) (a moving bank's newcomer    control
                         under its own id, from its first tick in the bank)
  /pac/bank/slots        run, k, fid, id, J, C, p: a moving bank's slots at tick k  control
                         in slot order (arrays, a field per parameter of θ) and     + bank
                         their posterior p(k)
  /pac/bank/move         run, k, kind, index, added, added_J, added_C, retired,     bank
                         retired_J, retired_C: a move of a moving bank, once (a
                         field added_<p>, retired_<p> per parameter of θ)
  /pac/heading/truth     run, k, t, deg: the true heading x1(k)                     truth
  /pac/heading/estimate  run, k, fid, deg: the fused estimate x̂1(k|k)               control
  /pac/heading/command   run, k, t, deg: ψ_cmd(k)                                   measure.
  /pac/heading/measured  run, k, t, deg: z(k)                                       measure.
  /pac/state/truth       run, k, t, x: the true state by name                       truth
  /pac/state/estimate    run, k, fid, x: the fused estimate x̂(k|k) by name          control
  /pac/theta/truth       run, k, t, theta: the true θ(k) by name                    truth
  /pac/u                 run, k, fid, V: the adaptive control u(k) = Σ p_i u_i(k)   control
  /pac/u/applied         run, k, V: u(k) as the plant applied it (``u_applied`` of  measure.
                         measurement k+1)
  /pac/u_i/<wid>         run, k, V: the worker's u_i(k)                             report
                         (V: the paper's control unit; another model's names the field)
  /pac/fusion            run, k, fid, fallback, n_alive, n_missing, alive, missing, control
                         rejected
  /pac/missed            run, k, missed: no control for k was applied               measure.
  /pac/latency           run, k, fid, ms: measurement k received to control k       control
                         received
  /pac/alive             plant, n_worker, n_fusion, worker, fusion, monitor,        tokens
                         recorder: who holds a liveliness token
  ====================== ========================================================== =========

  The heading's channels and the names of ``x`` and ``theta`` are the paper's model's;
  another model's name its reference state, measurement, states and parameters, with their
  units (:func:`model_channels`: ``/pac/angle/truth.deg`` for the DC motor).
  The controls of a tick are its fusion replicas'; the derived channels take the first one
  received (replicas agree), and so the first Bank of a move (docs/protocol.md §6.9).
  ``missed`` is :class:`~pac.observe.telemetry.LoopView`'s verdict (one tick of grace).
  Without a fixed run the derived channels follow the run of the latest measurement, as
  ``pac monitor`` does.

Foxglove decodes a subset of JSON Schema (its ``parseJsonSchema``): an object with
``properties``, every property of one ``type`` (boolean, string, number, integer, object with
``properties``, or array of ``items`` of one of these but array), no ``$ref``, ``anyOf`` or
``null``. :func:`foxglove_schema` rewrites msgspec's schemas into that subset: references
inlined, optional fields (omitted when absent, never null) of their one type, an ``enum`` given
its type, fixed-size tuples as ``items`` with their length, matrices flattened, maps as
objects with no fixed properties; the validating keywords (ranges, lengths, required) stay.
Timestamps are the receive time in ns since the Unix epoch (``log_time`` and
``publish_time`` of a recording, the message time of the live server).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Final

import msgspec

from pac import wire
from pac.core.scenario import ModelFamily
from pac.observe.telemetry import KEY_REJECTS, LoopView
from pac.wire.codec import decode_message

MESSAGE_ENCODING: Final = "json"
SCHEMA_ENCODING: Final = "jsonschema"
JSON_SCHEMA_DIALECT: Final = "https://json-schema.org/draft/2020-12/schema"

KIND_SAMPLE: Final = "sample"
KIND_LIVELINESS: Final = "liveliness"
KIND_REJECTED: Final = "rejected"
KIND_DERIVED: Final = "derived"

REJECTED_TOPIC: Final = "/pac/rejected"
#: Bytes of a rejected payload kept (base64) in its ``/pac/rejected`` message.
REJECTED_KEEP_BYTES: Final = wire.MAX_PAYLOAD_BYTES
_KEEP_TICKS: Final = 64  # per-tick bookkeeping kept behind the newest tick
_KEYS_KEPT: Final = 4096  # parsed keys remembered (a flood of new keys only clears them)

_encode: Final = msgspec.json.Encoder().encode
_to_builtins: Final = msgspec.to_builtins


# ---------------------------------------------------------------------------------------------
# schemas


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: its topic, schema (name and JSON Schema) and kind (channel metadata)."""

    topic: str
    schema_name: str
    schema: Mapping[str, Any] = field(hash=False, compare=False)
    kind: str

    @cached_property
    def schema_data(self) -> bytes:
        """The JSON Schema as the bytes of the schema record (or of the advertisement)."""
        return json.dumps(self.schema).encode()

    @property
    def metadata(self) -> dict[str, str]:
        return {"kind": self.kind}


@dataclass(frozen=True)
class Out:
    """A message for channel ``spec``: ``data`` (JSON bytes) received at ``t_ns``."""

    spec: ChannelSpec
    t_ns: int
    data: bytes


def _json_type(values: list[Any]) -> str:
    if all(isinstance(v, bool) for v in values):
        return "boolean"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "integer"
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return "number"
    if all(isinstance(v, str) for v in values):
        return "string"
    raise ValueError(f"enum of mixed types {values!r}")


def _subset(node: Mapping[str, Any], defs: Mapping[str, Any]) -> dict[str, Any]:
    """``node`` in Foxglove's JSON Schema subset (module docstring)."""
    out = dict(node)
    ref = out.pop("$ref", None)
    if ref is not None:
        out = {**defs[ref.rsplit("/", 1)[-1]], **out}
    alternatives = out.pop("anyOf", None)
    if alternatives is not None:
        kept = [a for a in alternatives if a.get("type") != "null"]
        if [a.get("type") for a in kept] == ["number", "array"]:
            # Measurement.z: one output's number; a model of p outputs has its array in
            # model_message_schema
            kept = kept[:1]
        if len(kept) != 1:
            raise ValueError(f"no single type among {alternatives!r}")
        out = {**_subset(kept[0], defs), **out}
    if "enum" in out and "type" not in out:
        out["type"] = _json_type(out["enum"])
    out.pop("default", None)
    out.pop("title", None)
    kind = out.get("type")
    if kind == "object":
        out["properties"] = {k: _subset(v, defs) for k, v in out.get("properties", {}).items()}
        if isinstance(out.get("additionalProperties"), Mapping):
            out["additionalProperties"] = _subset(out["additionalProperties"], defs)
    elif kind == "array":
        prefix = out.pop("prefixItems", None)
        if prefix is not None:
            if any(p != prefix[0] for p in prefix):
                raise ValueError(f"a tuple of mixed items {prefix!r}")
            out["items"] = prefix[0]
        out["items"] = items = _subset(out["items"], defs)
        if items.get("type") == "array":  # a matrix: its rows one after the other
            rows, cols = out["maxItems"], items["maxItems"]
            if out.get("minItems") == rows and items.get("minItems") == cols:
                out = {"type": "array", "items": items["items"], "minItems": rows * cols,
                       "maxItems": rows * cols, "description": f"{rows}x{cols}, row-major"}
            else:  # a covariance: n x n, n the state vector's length
                out = {"type": "array", "items": items["items"],
                       "minItems": out.get("minItems", 0) * items.get("minItems", 0),
                       "maxItems": rows * cols,
                       "description": "n x n, row-major (n = the length of x)"}
    elif kind is None:
        raise ValueError(f"no type in {node!r}")
    return out


def foxglove_schema(schema: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON Schema of an object (as ``msgspec.json.schema`` writes it, ``$defs`` and all)
    in the subset Foxglove decodes (module docstring)."""
    defs = schema.get("$defs", {})
    root = {k: v for k, v in schema.items() if k != "$defs"}
    out = _subset(root, defs)
    if out.get("type") != "object":
        raise ValueError("a channel's schema must be an object")
    return out


@dataclass(frozen=True)
class _Form:
    """The JSON form of one message class: its schema and its flattened matrices."""

    cls: type[Any]
    schema: Mapping[str, Any]
    matrices: Mapping[str, int]  # field -> row length (0: square, n x n)


def _form(cls: type[Any]) -> _Form:
    raw = msgspec.json.schema(cls)
    body = foxglove_schema(raw)
    props = raw["$defs"][raw["$ref"].rsplit("/", 1)[-1]]["properties"]  # the message's own
    matrices = {name: len(p["prefixItems"][0]["prefixItems"]) if "prefixItems" in p else 0
                for name, p in props.items()
                if p.get("type") == "array"
                and (p["prefixItems"][0] if "prefixItems" in p else p["items"]).get("type")
                == "array"}
    doc = (cls.__doc__ or cls.__name__).strip().splitlines()[0].replace("``", "")
    schema = {"$schema": JSON_SCHEMA_DIALECT, "title": f"pac.{cls.__name__}",
              "description": doc, **body}
    return _Form(cls, schema, matrices)


_MESSAGE_CLASSES: Final = (wire.Measurement, wire.Truth, wire.WorkerReport, wire.FusionControl,
                           wire.FusionState, wire.Bank, wire.HeadingCommand, wire.Probe,
                           wire.Ready)
_FORMS: Final[dict[type[Any], _Form]] = {c: _form(c) for c in _MESSAGE_CLASSES}
_CLASS_OF_KIND: Final[dict[wire.KeyKind, type[Any]]] = {
    wire.KeyKind.MEASUREMENT: wire.Measurement, wire.KeyKind.PROGRESS: wire.Measurement,
    wire.KeyKind.TRUTH: wire.Truth, wire.KeyKind.HEADING_CMD: wire.HeadingCommand,
    wire.KeyKind.WORKER_REPORT: wire.WorkerReport,
    wire.KeyKind.FUSION_CONTROL: wire.FusionControl,
    wire.KeyKind.FUSION_STATE: wire.FusionState, wire.KeyKind.FUSION_BANK: wire.Bank,
    wire.KeyKind.PROBE: wire.Probe,
    wire.KeyKind.READY: wire.Ready,
}


def message_schema(cls: type[Any]) -> Mapping[str, Any]:
    """The JSON Schema ``pac.<Message>`` of a protocol message class (:data:`_FORMS`)."""
    return _FORMS[cls].schema


def model_message_schema(cls: type[Any], model: ModelFamily) -> Mapping[str, Any]:
    """:func:`message_schema` of ``cls`` with the model's names: ``x`` described by its states
    and units (in order), ``theta`` given a property per parameter with its unit (others stay
    allowed: the wire's bound is on the count, not the names), and a Measurement's ``z`` of a
    model of p > 1 outputs its array of p, described by the outputs."""
    schema = json.loads(json.dumps(_FORMS[cls].schema))
    props = schema["properties"]
    if "z" in props and model.p > 1:
        props["z"] = {"type": "array", "items": {"type": "number"}, "minItems": model.p,
                      "maxItems": model.p, "description": "z by output: " + ", ".join(
                          f"{y} [{unit}]" for y, unit in zip(model.outputs, model.output_units,
                                                              strict=True))}
    if "x" in props:
        props["x"]["description"] = "x by state: " + ", ".join(
            f"{name} [{unit}]" for name, unit in zip(model.states, model.state_units,
                                                      strict=True))
    if "theta" in props:
        props["theta"]["properties"] = {
            name: {**props["theta"]["additionalProperties"], "description": f"[{unit}]"}
            for name, unit in zip(model.parameters, model.parameter_units, strict=True)}
    return schema


def to_json(msg: wire.Message) -> bytes:
    """A protocol message as JSON: its wire form, a matrix flattened row-major."""
    form = _FORMS[type(msg)]
    if not form.matrices:
        return _encode(msg)
    d = _to_builtins(msg)
    for name in form.matrices:
        d[name] = [v for row in d[name] for v in row]
    return _encode(d)


def from_json(key: str, data: Mapping[str, Any]) -> wire.Message:
    """The protocol message of :func:`to_json`'s ``data`` recorded on ``key``, validated as
    when it was received (WireError otherwise)."""
    cls = _CLASS_OF_KIND.get(wire.parse_key(key).kind)
    if cls is None:
        raise wire.WireError(f"{key}: the key carries no message", reason=wire.RejectReason.KEY)
    fields = dict(data)
    for name, n in _FORMS[cls].matrices.items():
        flat = fields.get(name)
        if isinstance(flat, list):
            n = n or max(1, math.isqrt(len(flat)))  # n x n: a non-square length is refused
            fields[name] = [flat[i:i + n] for i in range(0, len(flat), n)]
    unknown = sorted(set(fields) - {"v", *cls.__struct_fields__})
    if unknown:  # a recording holds pac's messages only: none has a field pac does not know
        raise wire.WireError(f"{cls.__name__}: unknown fields {unknown}",
                             reason=wire.RejectReason.MISSING)
    return decode_message(cls, msgspec.msgpack.encode(fields))


def _object(title: str, description: str, properties: dict[str, dict[str, Any]], *,
            required: list[str] | None = None, **extra: Any) -> dict[str, Any]:
    return {"$schema": JSON_SCHEMA_DIALECT, "title": title, "description": description,
            "type": "object", "properties": properties,
            "required": list(properties) if required is None else required, **extra}


_RUN: Final = {"type": "string", "minLength": 1}
_TICK: Final = {"type": "integer", "minimum": 0}
_ID: Final = {"type": "string", "minLength": 1}
_NUMBER: Final = {"type": "number"}
_BOOL: Final = {"type": "boolean"}
_COUNT: Final = {"type": "integer", "minimum": 0}
_IDS: Final = {"type": "array", "items": _ID}
_PROBABILITY: Final = {"type": "number", "minimum": 0.0, "maximum": 1.0}
_POSITIVE: Final = {"type": "number", "exclusiveMinimum": 0.0}


def _derived(topic: str, title: str, description: str,
             properties: dict[str, dict[str, Any]]) -> ChannelSpec:
    return ChannelSpec(topic, title, _object(title, description, properties), KIND_DERIVED)


#: Fields of the reference state's channels other than its value (run, tick, time or replica).
_FIXED_FIELDS: Final = frozenset({"run", "k", "t", "fid"})


def unit_field(unit: str) -> str:
    """The field that holds a quantity in ``unit`` on a derived channel: the unit itself when
    it is an identifier other than a fixed field (``deg``, ``m``, ``rad``), else ``value``
    (``deg/s``, ``kg m^2``, no unit)."""
    return unit if unit.isidentifier() and unit not in _FIXED_FIELDS else "value"


def _state_fields(names: tuple[str, ...], units: tuple[str, ...], what: str
                  ) -> dict[str, Any]:
    return {"type": "object", "description": what,
            "properties": {name: {"type": "number", "description": f"[{unit}]"}
                           for name, unit in zip(names, units, strict=True)},
            "required": list(names)}


@dataclass(frozen=True)
class ModelChannels:
    """The derived channels that name the model's quantities (docs/foxglove.md): the
    reference state's truth, fused estimate and command on ``/pac/<reference>/...``, each
    measured output on ``/pac/<state>/measured`` when it is one state (``/pac/y/measured``
    otherwise, ``/pac/y0/measured`` … of several outputs: ``ModelFamily.outputs``), each
    value in the field :func:`unit_field` of its unit; every state by name on
    ``/pac/state/truth`` and ``/pac/state/estimate``; θ(k) by name on ``/pac/theta/truth``;
    a moving bank's slots and moves on ``/pac/bank/slots`` and ``/pac/bank/move``, a field
    per parameter (``J``, ``added_J``, ...); the control u on ``/pac/u``, ``/pac/u/applied``
    and ``/pac/u_i/<wid>`` (:meth:`worker_control`) in the field of the model's
    ``control_unit``. The paper's model gives ``/pac/heading/truth.deg``,
    ``/pac/bank/slots.J``, ``/pac/u.V`` and so on."""

    model: ModelFamily
    truth: ChannelSpec
    estimate: ChannelSpec
    command: ChannelSpec
    measured: tuple[ChannelSpec, ...]  # one per output
    state_truth: ChannelSpec
    state_estimate: ChannelSpec
    theta_truth: ChannelSpec
    bank_slots: ChannelSpec
    bank_move: ChannelSpec
    control: ChannelSpec
    applied: ChannelSpec
    worker_control_schema: dict[str, Any]

    @property
    def specs(self) -> tuple[ChannelSpec, ...]:
        return (self.truth, self.estimate, self.command, *self.measured, self.state_truth,
                self.state_estimate, self.theta_truth, self.bank_slots, self.bank_move,
                self.control, self.applied)

    @property
    def control_field(self) -> str:
        """The field of u on the control channels: its unit's (``V`` for the paper's)."""
        return unit_field(self.model.control_unit)

    def worker_control(self, wid: str) -> ChannelSpec:
        """``/pac/u_i/<wid>``: one worker's u_i(k)."""
        return ChannelSpec(f"/pac/u_i/{wid}", "pac.WorkerControl", self.worker_control_schema,
                           KIND_DERIVED)

    @property
    def reference_field(self) -> str:
        return unit_field(self.model.state_units[self.model.reference_index])

    @property
    def measured_fields(self) -> tuple[str, ...]:
        """The field of each output's channel: its unit's."""
        return tuple(unit_field(u) for u in self.model.output_units)

    def states(self, x: tuple[float, ...]) -> dict[str, float] | None:
        """x by state name, None for a state of another size than the model's."""
        names = self.model.states
        return dict(zip(names, x, strict=True)) if len(x) == len(names) else None


#: Topics of the model's channels under /pac/ whose names a state's would take.
_OWN_TOPICS: Final = frozenset({"state", "theta"})


def _topic(name: str) -> str:
    """A state's name as a topic's part: itself, or ``x_<name>`` for ``state`` and ``theta``
    (the names of the channels of every state and of θ)."""
    return f"x_{name}" if name in _OWN_TOPICS else name


def _title(name: str) -> str:
    """A state's name as part of a schema name: ``pitch rate`` -> ``PitchRate``."""
    words = "".join(c if c.isalnum() else " " for c in name).split()
    return "".join(w[:1].upper() + w[1:] for w in words) or "State"


def model_channels(model: ModelFamily | None = None) -> ModelChannels:
    """The derived channels of ``model`` (default: the paper's), :class:`ModelChannels`."""
    fam = model if model is not None else ModelFamily()
    r = fam.reference_index
    ref, ref_unit = fam.states[r], fam.state_units[r]
    ref_field = unit_field(ref_unit)

    def channel(topic: str, name: str, what: str, source: str, field_: str, unit: str
                ) -> ChannelSpec:
        return _derived(topic, name, f"{what} [{unit}]",
                        {"run": _RUN, "k": _TICK, source: _NUMBER if source == "t" else _ID,
                         field_: _NUMBER})

    def states(topic: str, name: str, what: str, source: str) -> ChannelSpec:
        return _derived(topic, name, what,
                        {"run": _RUN, "k": _TICK, source: _NUMBER if source == "t" else _ID,
                         "x": _state_fields(fam.states, fam.state_units, "by state name")})

    x1 = f"x{r + 1}"
    u_unit, u_field = fam.control_unit, unit_field(fam.control_unit)
    theta_units = ", ".join(f"{p} [{u}]" for p, u in zip(fam.parameters, fam.parameter_units,
                                                         strict=True))
    return ModelChannels(
        model=fam,
        truth=channel(f"/pac/{_topic(ref)}/truth", f"pac.{_title(_topic(ref))}Truth",
                      f"the true {ref} {x1}(k) (Truth)", "t", ref_field, ref_unit),
        estimate=channel(f"/pac/{_topic(ref)}/estimate", f"pac.{_title(_topic(ref))}Estimate",
                         f"the fused estimate x̂{r + 1}(k|k) of the {ref} of the first control "
                         "of tick k", "fid", ref_field, ref_unit),
        command=channel(f"/pac/{_topic(ref)}/command", f"pac.{_title(_topic(ref))}Command",
                        f"the {ref} command ψ_cmd(k) (Measurement)", "t", ref_field, ref_unit),
        measured=tuple(
            channel(f"/pac/{_topic(y)}/measured", f"pac.{_title(_topic(y))}Measured",
                    f"the measured {_topic(y)} z{'' if fam.p == 1 else j + 1}(k) = "
                    f"{'H' if fam.p == 1 else f'H[{j}]'} x(k) + v(k) (Measurement)", "t",
                    unit_field(unit), unit)
            for j, (y, unit) in enumerate(zip(fam.outputs, fam.output_units, strict=True))),
        state_truth=states("/pac/state/truth", "pac.StateTruth",
                           "the true state x(k) (Truth), by state name with its unit", "t"),
        state_estimate=states("/pac/state/estimate", "pac.StateEstimate",
                              "the fused estimate x̂(k|k) of the first control of tick k, by "
                              "state name with its unit", "fid"),
        theta_truth=_derived(
            "/pac/theta/truth", "pac.ThetaTruth",
            "the true parameters θ(k) in force at tick k (Truth), by name with their units",
            {"run": _RUN, "k": _TICK, "t": _NUMBER,
             "theta": _state_fields(fam.parameters, fam.parameter_units, "by parameter name")}),
        bank_slots=_derived(
            "/pac/bank/slots", "pac.BankSlots",
            f"a moving bank at tick k (the Bank in force): its slots in slot order, their θ "
            f"({theta_units}) and posterior p(k) of the first control of tick k (0: not fused)",
            {"run": _RUN, "k": _TICK, "fid": _ID, "id": {"type": "array", "items": _ID},
             **{p: {"type": "array", "items": _POSITIVE} for p in fam.parameters},
             "p": {"type": "array", "items": _PROBABILITY}}),
        bank_move=_derived(
            "/pac/bank/move", "pac.BankMoveDerived",
            f"a move of a moving bank decided at tick k: added (id, θ: {theta_units}) takes "
            f"slot index from retired at k + 1",
            {"run": _RUN, "k": _TICK, "kind": {"type": "string"}, "index": _COUNT,
             "added": _ID, **{f"added_{p}": _POSITIVE for p in fam.parameters},
             "retired": _ID, **{f"retired_{p}": _POSITIVE for p in fam.parameters}}),
        control=_derived("/pac/u", "pac.Control",
                         f"the adaptive control u(k) of the first control of tick k [{u_unit}]",
                         {"run": _RUN, "k": _TICK, "fid": _ID, u_field: _NUMBER}),
        applied=_derived("/pac/u/applied", "pac.AppliedControl",
                         "u(k) as the plant applied it over [k, k+1): u_applied of "
                         f"measurement k+1 [{u_unit}]",
                         {"run": _RUN, "k": _TICK, u_field: _NUMBER}),
        worker_control_schema=_object(
            "pac.WorkerControl", f"the worker's control u_i(k) (WorkerReport) [{u_unit}]",
            {"run": _RUN, "k": _TICK, u_field: _NUMBER}))

FUSION: Final = _derived("/pac/fusion", "pac.Fusion",
                         "the first control of tick k: fallback, who was fused (A(k)) and who "
                         "was missing", {"run": _RUN, "k": _TICK, "fid": _ID,
                                         "fallback": _BOOL, "n_alive": _COUNT,
                                         "n_missing": _COUNT, "alive": _IDS, "missing": _IDS,
                                         "rejected": _COUNT})
MISSED: Final = _derived("/pac/missed", "pac.Missed",
                         "tick k had no applied control (the plant held u(k-1))",
                         {"run": _RUN, "k": _TICK, "missed": _BOOL})
LATENCY: Final = _derived("/pac/latency", "pac.Latency",
                          "measurement k received to the first control of tick k received "
                          "[ms]", {"run": _RUN, "k": _TICK, "fid": _ID, "ms": _NUMBER})
ALIVE: Final = _derived("/pac/alive", "pac.Alive",
                        "who holds a liveliness token (pac/<vehicle>/alive/<role>/<id>)",
                        {"plant": _BOOL, "n_worker": _COUNT, "n_fusion": _COUNT,
                         "worker": _IDS, "fusion": _IDS, "monitor": _IDS, "recorder": _IDS})
REJECTED: Final = ChannelSpec(REJECTED_TOPIC, "pac.Rejected", _object(
    "pac.Rejected", "a payload or key the protocol refuses (docs/protocol.md §8)",
    {"key": {"type": "string"}, "kind": {"type": "string"}, "reason": {"type": "string"},
     "error": {"type": "string"}, "size": _COUNT,
     "payload": {"type": "string", "contentEncoding": "base64",
                 "description": f"the payload (its first {REJECTED_KEEP_BYTES} bytes)"}}),
    KIND_REJECTED)
_LIVELINESS_SCHEMA: Final = _object("pac.Liveliness",
                                    "a liveliness token appeared (true) or vanished (false)",
                                    {"alive": _BOOL})


def posterior_spec(ids: list[str]) -> ChannelSpec:
    """``/pac/posterior``: a field per hypothesis id (those of ``ids`` named in the schema,
    any other allowed: a moving bank's newcomers, whose ids appear mid-run), ``p_i(k)``; an
    id absent from a message was not fused (or is not in the bank at k)."""
    schema = _object("pac.Posterior", "the posterior p_i(k) after z(k) of the first control "
                     "of tick k, one field per hypothesis fused",
                     dict.fromkeys(ids, _PROBABILITY), required=[],
                     additionalProperties=_PROBABILITY)
    return ChannelSpec("/pac/posterior", "pac.Posterior", schema, KIND_DERIVED)


# ---------------------------------------------------------------------------------------------
# the channels of a loop


@dataclass
class _RunTicks:
    """Per-tick bookkeeping of the run the derived channels follow."""

    run: str | None
    controlled: set[int] = field(default_factory=set)  # ticks whose first control was seen
    measured_ns: dict[int, int] = field(default_factory=dict)  # k -> receive time of z(k)

    def prune(self, k: int) -> None:
        if len(self.measured_ns) > 2 * _KEEP_TICKS:
            floor = k - _KEEP_TICKS
            self.measured_ns = {j: t for j, t in self.measured_ns.items() if j >= floor}
            self.controlled = {j for j in self.controlled if j >= floor}


class LoopChannels:
    """What an observer receives, as Foxglove messages (module docstring). Pure: no I/O, no
    threads; feed it from one thread.

    Parameters
    ----------
    vehicle
        Only keys of ``pac/<vehicle>`` are taken; others are ignored.
    run
        If given, only this run's messages (and those without a run: heading commands,
        liveliness, rejected payloads) come out; the others are counted in :attr:`ignored`.
    u_max
        The scenario's actuator limit, for the ``missed`` verdict (:class:`LoopView`).
    model
        The scenario's model (default: the paper's): the names, units and parameters of the
        derived channels (:func:`model_channels`) and of the schemas of ``x`` and ``theta``
        (:func:`model_message_schema`).

    Attributes
    ----------
    runs : the run ids of the messages seen, in the order first seen (whether kept or not).
    ignored : messages left out by run id (with ``run``).
    """

    def __init__(self, vehicle: str = wire.DEFAULT_VEHICLE, *, run: str | None = None,
                 u_max: float | None = None, model: ModelFamily | None = None) -> None:
        self.vehicle = vehicle
        self.run = run
        self.model = model_channels(model)
        self.view = LoopView(vehicle, run=run, u_max=u_max, model=self.model.model)
        self.runs: list[str] = []
        self.ignored: dict[str, int] = {}
        self._seen: set[str] = set()
        self._runs_taken = 0
        self._specs: dict[str, ChannelSpec] = {}
        self._schemas: dict[type[Any], Mapping[str, Any]] = {}
        self._ticks = _RunTicks(run)
        self._prefix = wire.vehicle_prefix(vehicle) + "/"
        self._keys: dict[str, wire.ParsedKey] = {}  # the keys seen, parsed

    def take_new_runs(self) -> list[str]:
        """The run ids first seen since the previous call."""
        new = self.runs[self._runs_taken:]
        self._runs_taken = len(self.runs)
        return new

    # -- input ------------------------------------------------------------------------------
    def on_sample(self, t_ns: int, key: str, payload: bytes) -> list[Out]:
        """One publication received at ``t_ns``: its message (or its rejection) and what it
        derives."""
        if not key.startswith(self._prefix):
            return []
        parsed = self._keys.get(key)
        if parsed is None:
            try:
                parsed = wire.parse_key(key)
            except wire.WireError as exc:
                return [self._rejected(t_ns, key, KEY_REJECTS, exc, payload)]
            if len(self._keys) >= _KEYS_KEPT:
                self._keys.clear()
            self._keys[key] = parsed
        kind = parsed.kind
        try:
            msg = wire.decode_any(key, payload, parsed=parsed)
        except wire.WireError as exc:
            return [self._rejected(t_ns, key, kind.value, exc, payload)]
        if isinstance(msg, wire.WorkerReports):  # each entry on its wid's report channel, as
            # if it had come alone: a recording holds the same channels either way
            return [out for rep in msg.reports for out in self._on_message(
                t_ns, wire.worker_report_key(parsed.vehicle, rep.wid), kind, rep)]
        return self._on_message(t_ns, key, kind, msg)

    def _on_message(self, t_ns: int, key: str, kind: wire.KeyKind,
                    msg: wire.Message) -> list[Out]:
        run = getattr(msg, "run", None)
        if run is not None:
            if run not in self._seen:
                self._seen.add(run)
                self.runs.append(run)
            if self.run is not None and run != self.run:
                self.ignored[run] = self.ignored.get(run, 0) + 1
                return []
        out = [Out(self._protocol_spec(key, type(msg)), t_ns, to_json(msg))]
        if kind is not wire.KeyKind.PROGRESS:  # copies of measurements, for `pac run`
            self._derive(t_ns, msg, out)
        return out

    def on_liveliness(self, t_ns: int, key: str, alive: bool) -> list[Out]:
        """A liveliness token appeared (``alive``) or vanished at ``t_ns``."""
        spec = self._specs.get(key)
        if spec is None:
            spec = self._specs[key] = ChannelSpec(key, "pac.Liveliness", _LIVELINESS_SCHEMA,
                                                  KIND_LIVELINESS)
        out = [Out(spec, t_ns, _encode({"alive": bool(alive)}))]
        self.view.on_liveliness(key, alive)
        roles = self.view.alive
        out.append(Out(ALIVE, t_ns, _encode({
            "plant": wire.ROLE_PLANT in roles.get(wire.ROLE_PLANT, ()),
            "n_worker": len(roles.get(wire.ROLE_WORKER, ())),
            "n_fusion": len(roles.get(wire.ROLE_FUSION, ())),
            **{role: sorted(roles.get(role, ())) for role in (
                wire.ROLE_WORKER, wire.ROLE_FUSION, wire.ROLE_MONITOR, wire.ROLE_RECORDER)}})))
        return out

    # -- output -----------------------------------------------------------------------------
    def _protocol_spec(self, key: str, cls: type[Any]) -> ChannelSpec:
        spec = self._specs.get(key)
        if spec is None:
            schema = self._schemas.get(cls)
            if schema is None:
                schema = self._schemas[cls] = model_message_schema(cls, self.model.model)
            spec = self._specs[key] = ChannelSpec(key, schema["title"], schema, KIND_SAMPLE)
        return spec

    def _rejected(self, t_ns: int, key: str, kind: str, exc: wire.WireError,
                  payload: bytes) -> Out:
        data = bytes(payload[:REJECTED_KEEP_BYTES])
        return Out(REJECTED, t_ns, _encode({
            "key": key, "kind": kind, "reason": exc.reason.value, "error": str(exc),
            "size": len(payload), "payload": base64.b64encode(data).decode()}))

    def _derive(self, t_ns: int, msg: Any, out: list[Out]) -> None:
        view = self.view
        if isinstance(msg, wire.Measurement):
            view.on_measurement(msg, t_ns / 1e9)
            if view.run != self._ticks.run:
                self._ticks = _RunTicks(view.run)
            if msg.run != view.run:
                return
            self._ticks.measured_ns.setdefault(msg.k, t_ns)
            self._ticks.prune(msg.k)
            tick = {"run": msg.run, "k": msg.k, "t": msg.t}
            mc = self.model
            out.append(Out(mc.command, t_ns, _encode({**tick, mc.reference_field: msg.psi_cmd})))
            for measured, field_, z in zip(mc.measured, mc.measured_fields, msg.outputs,
                                           strict=False):
                out.append(Out(measured, t_ns, _encode({**tick, field_: z})))
            if msg.k >= 1:
                out.append(Out(mc.applied, t_ns, _encode(
                    {"run": msg.run, "k": msg.k - 1, mc.control_field: msg.u_applied})))
        elif not self._followed(msg.run):
            return
        elif isinstance(msg, wire.Truth):
            self._truth(t_ns, msg, out)
            return
        elif isinstance(msg, wire.WorkerReport):
            topic = f"/pac/u_i/{msg.wid}"
            spec = self._specs.get(topic)
            if spec is None:
                spec = self._specs[topic] = self.model.worker_control(msg.wid)
            out.append(Out(spec, t_ns, _encode(
                {"run": msg.run, "k": msg.k, self.model.control_field: msg.u})))
            return
        elif isinstance(msg, wire.FusionControl):
            view.on_control(msg)
            if msg.k not in self._ticks.controlled:
                self._ticks.controlled.add(msg.k)
                self._first_control(t_ns, msg, out)
        elif isinstance(msg, wire.Bank):
            moves = view.moves_total
            view.on_bank(msg)
            if view.moves_total > moves and msg.move is not None:
                out.append(Out(self.model.bank_move, t_ns,
                               _encode(_move_fields(msg.run, msg.move, self.model.model))))
            return
        else:
            return
        while view.verdicts:
            k, missed = view.verdicts.popleft()
            out.append(Out(MISSED, t_ns, _encode({"run": view.run, "k": k, "missed": missed})))

    def _followed(self, run: str) -> bool:
        """A message of the run the derived channels follow (any, before a measurement)."""
        return self.view.run is None or run == self.view.run

    def _truth(self, t_ns: int, msg: wire.Truth, out: list[Out]) -> None:
        mc = self.model
        tick = {"run": msg.run, "k": msg.k, "t": msg.t}
        x = mc.states(msg.x)
        if x is not None:  # a state of another size names no state of the model
            out.append(Out(mc.truth, t_ns, _encode(
                {**tick, mc.reference_field: msg.x[mc.model.reference_index]})))
            out.append(Out(mc.state_truth, t_ns, _encode({**tick, "x": x})))
        if set(msg.theta) == set(mc.model.parameters):
            out.append(Out(mc.theta_truth, t_ns, _encode(
                {**tick, "theta": {p: msg.theta[p] for p in mc.model.parameters}})))

    def _first_control(self, t_ns: int, c: wire.FusionControl, out: list[Out]) -> None:
        spec = self._specs.get("/pac/posterior")
        if spec is None:
            ids = list(dict.fromkeys([*c.posterior, *c.alive, *c.missing]))
            spec = self._specs["/pac/posterior"] = posterior_spec(ids)
        tick = {"run": c.run, "k": c.k, "fid": c.fid}
        out.append(Out(spec, t_ns, _encode(dict(c.posterior))))
        mc = self.model
        x = mc.states(c.x)
        if x is not None:  # a state of another size names no state of the model
            out.append(Out(mc.estimate, t_ns, _encode(
                {**tick, mc.reference_field: c.x[mc.model.reference_index]})))
            out.append(Out(mc.state_estimate, t_ns, _encode({**tick, "x": x})))
        out.append(Out(mc.control, t_ns, _encode({**tick, mc.control_field: c.u})))
        out.append(Out(FUSION, t_ns, _encode({
            **tick, "fallback": c.fallback, "n_alive": len(c.alive),
            "n_missing": len(c.missing), "alive": list(c.alive), "missing": list(c.missing),
            "rejected": c.rejected})))
        slots = self.view.slots_at(c.k)
        if slots is not None:  # a moving bank
            out.append(Out(mc.bank_slots, t_ns, _encode({
                **tick, "id": [s.id for s in slots],
                **{p: [s.theta.get(p) for s in slots] for p in mc.model.parameters},
                "p": [c.posterior.get(s.id, 0.0) for s in slots]})))
        measured = self._ticks.measured_ns.get(c.k)
        if measured is not None:
            out.append(Out(LATENCY, t_ns, _encode({**tick, "ms": (t_ns - measured) / 1e6})))


def _move_fields(run: str, m: wire.BankMove, model: ModelFamily) -> dict[str, Any]:
    names = model.parameters
    return {"run": run, "k": m.k, "kind": m.kind, "index": m.index, "added": m.added.id,
            **{f"added_{p}": m.added.theta.get(p) for p in names},
            "retired": m.retired.id,
            **{f"retired_{p}": m.retired.theta.get(p) for p in names}}
