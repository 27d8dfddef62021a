"""Recordings of the loop: every sample on ``pac/<vehicle>/**`` in an MCAP file
(docs/architecture.md §7) that Foxglove opens and plots (docs/foxglove.md).

File layout (MCAP, the robotics ecosystem's recording format; https://mcap.dev/spec): the
channels of :mod:`pac.observe.foxglove`, every one JSON (message encoding ``json``) under a
JSON Schema (schema encoding ``jsonschema``), its kind in the channel metadata ``kind``:

* ``sample``: one channel per protocol key, each message the received message's wire form as
  JSON (schema ``pac.<Message>``);
* ``rejected``: ``/pac/rejected``, each payload or key the protocol refused, with the reason
  and the payload (base64): a recording is evidence;
* ``liveliness``: one channel per token key of ``pac/<vehicle>/alive/**``, ``{"alive": bool}``;
* ``derived``: the quantities to plot (posterior per hypothesis, a moving bank's slots and
  moves, heading truth / estimate / command, u and each u_i, the fused and missing workers,
  missed ticks, latency, who is alive);

``log_time`` and ``publish_time`` are the receive time in ns since the Unix epoch (of the
sample a derived message comes from), ``sequence`` the message's index on its channel; an
optional attachment ``scenario.toml`` (``pac record --scenario``) with ``model/<path>``, the
files its model names (a ``file.py:function`` factory or truth), so that the model and the
desired control can be rebuilt from the recording alone; a metadata record ``pac.recording``
(format, vehicle, key expression, start time, counts, the runs seen).

With a run id (``pac record --run``) only that run's messages are written; without one every
run is, and a run after the first is warned of. :func:`read_recording` yields the recorded
entries in the order received; :func:`recording_to_arrays` rebuilds the ``runs.npz`` arrays of
docs/architecture.md §6 (M = 1) of one run from the measurements, the truth and the controls
(and a moving bank's Bank messages), so ``pac figures`` can draw from a recording.

One job per module, all re-exported here: :mod:`pac.observe.recording_writer` (the format's
constants, :class:`RecordingWriter`), :mod:`pac.observe.recorder` (the recorder role:
:class:`Recorder`, :func:`main`), :mod:`pac.observe.recording_reader` (:func:`read_recording`,
the metadata and the attached scenario) and :mod:`pac.observe.recording_arrays`
(:func:`recording_to_arrays`).
"""

from pac.observe.recorder import (
    RecordConfig,
    Recorder,
    RecordStats,
    SampleSink,
    main,
    scenario_text,
)
from pac.observe.recording_arrays import recording_to_arrays
from pac.observe.recording_reader import (
    Entry,
    read_recording,
    recording_metadata,
    recording_scenario,
)
from pac.observe.recording_writer import (
    CHUNK_SIZE,
    FLUSH_PERIOD_S,
    FORMAT_VERSION,
    MCAP_MAGIC,
    METADATA_NAME,
    SCENARIO_ATTACHMENT,
    RecordingError,
    RecordingWriter,
    is_recording,
)

__all__ = [
    "CHUNK_SIZE",
    "FLUSH_PERIOD_S",
    "FORMAT_VERSION",
    "MCAP_MAGIC",
    "METADATA_NAME",
    "SCENARIO_ATTACHMENT",
    "Entry",
    "RecordConfig",
    "RecordStats",
    "Recorder",
    "RecordingError",
    "RecordingWriter",
    "SampleSink",
    "is_recording",
    "main",
    "read_recording",
    "recording_metadata",
    "recording_scenario",
    "recording_to_arrays",
    "scenario_text",
]
