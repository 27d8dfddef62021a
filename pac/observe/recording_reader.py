"""Reading a recording (the file layout of :mod:`pac.observe.recording`): its entries in the
order received (:func:`read_recording`, also of a file cut short), its metadata and the
scenario attached to it."""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Collection, Iterator
from pathlib import Path, PurePosixPath
from typing import IO, Any, Final, NamedTuple

import msgspec
import tomllib
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from pac import files
from pac.core import scenario as scenario_mod
from pac.observe import foxglove
from pac.observe.foxglove import KIND_SAMPLE
from pac.observe.recording_writer import (
    METADATA_NAME,
    MODEL_ATTACHMENT_PREFIX,
    SCENARIO_ATTACHMENT,
    RecordingError,
    is_recording,
)

# ---------------------------------------------------------------------------------------------
# reading


_READ_ERRORS: Final = (McapError, ValueError, EOFError, KeyError, OSError)


def _open_reader(path: str | Path) -> tuple[IO[bytes], Any]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such recording")
    if not is_recording(p):
        raise RecordingError(f"{p}: not an MCAP file (bad magic)")
    f = p.open("rb")
    return f, make_reader(f)


class Entry(NamedTuple):
    """One recorded message: receive time [s since the Unix epoch], topic, kind of channel
    and the decoded JSON."""

    t: float
    topic: str
    kind: str
    data: dict[str, Any]


_decode_json: Final = msgspec.json.Decoder(dict[str, Any]).decode


def read_recording(path: str | Path, *, kinds: Collection[str] = (KIND_SAMPLE,)
                   ) -> Iterator[Entry]:
    """Every recorded message on a channel of one of ``kinds`` (default: the protocol
    messages; :data:`~pac.observe.foxglove.KIND_REJECTED`, ``KIND_LIVELINESS`` and
    ``KIND_DERIVED`` for the others), in the order received.

    An unfinished recording (``<file>.partial``: ``pac record`` stopped by a full disk or a
    crash) has no footer; it is read record by record, up to the first damaged one.

    Raises
    ------
    RecordingError
        If the file is not MCAP, is corrupt (a truncated file is read up to the damage) or is
        not of this format (a format-1 recording's channels are msgpack without a schema).
    """
    f, reader = _open_reader(path)
    partial = Path(path).name.endswith(files.PARTIAL_SUFFIX)
    with f:
        try:
            messages = (_unfinished_messages(f) if partial else
                        ((c, m) for _s, c, m in reader.iter_messages(log_time_order=False)))
            for channel, message in messages:
                if channel.message_encoding != foxglove.MESSAGE_ENCODING:
                    raise RecordingError(
                        f"{path}: channel {channel.topic!r} is {channel.message_encoding}, not "
                        f"json: a recording of format 1, which this pac does not read (record "
                        f"the loop again)")
                kind = channel.metadata.get("kind", KIND_SAMPLE)
                if kind in kinds:
                    yield Entry(message.log_time / 1e9, channel.topic, kind,
                                _decode_json(message.data))
        except (*_READ_ERRORS, msgspec.DecodeError) as exc:
            if isinstance(exc, RecordingError):
                raise
            raise RecordingError(f"{path}: unreadable recording ({exc})") from exc


def _unfinished_messages(f: IO[bytes]) -> Iterator[tuple[Channel, Message]]:
    """The messages of a recording without a footer, in the order written, up to the first
    record that cannot be read (where the writing stopped)."""
    channels: dict[int, Channel] = {}
    f.seek(0)  # make_reader may have looked for the footer
    with contextlib.suppress(*_READ_ERRORS):
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                yield channels[record.channel_id], record


def recording_metadata(path: str | Path) -> dict[str, str]:
    """The ``pac.recording`` metadata record (empty for a file without one)."""
    f, reader = _open_reader(path)
    with f:
        try:
            for m in reader.iter_metadata():
                if m.name == METADATA_NAME:
                    return dict(m.metadata)
        except _READ_ERRORS:
            pass
    return {}


#: The folders the attached model files of the recordings read are written to: kept while
#: the process runs (a moving bank's newcomer calls the factory later), removed at its exit.
_MODEL_FOLDERS: list[tempfile.TemporaryDirectory[str]] = []


def recording_scenario(path: str | Path, *, run_model_code: bool = False
                       ) -> scenario_mod.Scenario | None:
    """The scenario attached by ``pac record --scenario``, or None. When the recording also
    carries the files its model names (``model/<path>``) the scenario is loaded beside them,
    in a folder of this process's own, so that it needs no other file; else its files are
    looked for next to the recording. Loading those files runs their code, so a recording
    that carries them is refused unless ``run_model_code`` says its source is trusted
    (``pac figures --run-model-code``). An attachment whose path leaves that folder is
    refused."""
    f, reader = _open_reader(path)
    with f:
        try:
            attachments = list(reader.iter_attachments())
        except _READ_ERRORS:
            return None
    text = next((bytes(a.data) for a in attachments if a.name == SCENARIO_ATTACHMENT), None)
    if text is None:
        return None
    source = f"{path}:{SCENARIO_ATTACHMENT}"
    try:
        data = tomllib.loads(text.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{source}: not valid TOML ({exc})") from None
    models = {a.name[len(MODEL_ATTACHMENT_PREFIX):]: bytes(a.data) for a in attachments
              if a.name.startswith(MODEL_ATTACHMENT_PREFIX)}
    if models and not run_model_code:
        raise RecordingError(
            f"{path}: carries the code of its model ({', '.join(sorted(models))}), which "
            "reading it would run: pass --run-model-code (pac figures; run_model_code=True in "
            "Python) if you trust where the recording comes from, or give its scenario")
    if models:
        folder = Path(_model_folder(path, models))
        source = str(folder / SCENARIO_ATTACHMENT)
    return scenario_mod.from_dict(data, source)


def _model_folder(path: str | Path, models: dict[str, bytes]) -> str:
    """A folder of this process's own holding the attached model files at their paths."""
    for name in models:
        rel = PurePosixPath(name)
        if not name or rel.is_absolute() or ".." in rel.parts or "\\" in name:
            raise RecordingError(f"{path}: attachment {MODEL_ATTACHMENT_PREFIX + name!r}: "
                                 "must be a path inside the scenario's folder")
    folder = tempfile.TemporaryDirectory(prefix="pac-recording-model-")
    _MODEL_FOLDERS.append(folder)
    for name, data in models.items():
        target = Path(folder.name, *PurePosixPath(name).parts)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    return folder.name
