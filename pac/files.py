"""Files that never lie: every output is written under a temporary name beside its final one,
flushed to disk, then renamed over it (docs/outputs.md, "Files never lie").

A reader therefore sees either the old complete file or the new complete one, never a
truncated one: a full disk, a read-only directory or a crash mid-write leaves the old file in
place and removes the temporary. Every writer of the project's outputs (``summary.json``,
``runs.npz``, figures, recordings, exports, certificates, the plant's statistics and the
chaos report) goes through :func:`replacing`. An error is an :class:`OutputError` naming the
path and the cause, printed by the command line as one line.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

#: The suffix of a file being written (``runs.npz`` is written as ``runs.npz.partial``).
PARTIAL_SUFFIX = ".partial"


class OutputError(OSError):
    """An output that could not be written; the message names the path and the cause."""

    def __str__(self) -> str:
        return str(self.strerror)


def describe(exc: OSError) -> str:
    """The cause of ``exc`` in words, with the errno's name (``No space left on device
    (ENOSPC)``)."""
    name = errno.errorcode.get(exc.errno or 0)
    text = exc.strerror or str(exc)
    return f"{text} ({name})" if name else text


def output_error(path: Path | str, exc: OSError, what: str = "cannot write") -> OutputError:
    """An :class:`OutputError` of ``exc`` about ``path``, keeping its errno."""
    return OutputError(exc.errno or 0, f"{path}: {what}: {describe(exc)}")


def partial_path(path: Path) -> Path:
    """Where :func:`replacing` writes ``path`` before renaming it."""
    return path.with_name(path.name + PARTIAL_SUFFIX)


@contextlib.contextmanager
def replacing(path: Path | str, *, mode: int | None = None) -> Iterator[Path]:
    """Yield the temporary path to write ``path``'s new content to; on a clean exit flush it
    to disk (fsync) and rename it over ``path`` (its directory is created). On any error the
    temporary is removed, ``path`` is left as it was and an OSError becomes an
    :class:`OutputError` naming ``path``. ``mode``: the file's permissions (a private key's
    0600), set before any byte is written."""
    with replacing_all([path], mode=mode) as (tmp,):
        yield tmp


@contextlib.contextmanager
def replacing_all(paths: Sequence[Path | str], *, mode: int | None = None
                  ) -> Iterator[tuple[Path, ...]]:
    """:func:`replacing` for files that belong together (``summary.json`` and ``runs.npz``):
    every one is written and flushed before the first is renamed, so a failure in any leaves
    all the old ones in place."""
    finals = [Path(p) for p in paths]
    temps = tuple(partial_path(p) for p in finals)
    current = finals[0]
    try:
        for final, tmp in zip(finals, temps, strict=True):
            current = final
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp.unlink(missing_ok=True)  # a crashed writer's
            if mode is not None:
                os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode))
                os.chmod(tmp, mode)
        try:
            yield temps
        except OSError:  # the file being written is the last one begun
            begun = [f for f, t in zip(finals, temps, strict=True) if t.exists()]
            current = begun[-1] if begun else finals[0]
            raise
        for final, tmp in zip(finals, temps, strict=True):
            current = final
            _fsync(tmp)
        for final, tmp in zip(finals, temps, strict=True):
            current = final
            tmp.replace(final)
    except OSError as exc:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OutputError):
            raise
        raise output_error(current, exc) from None
    except BaseException:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
        raise


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes(path: Path | str, data: bytes, *, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` through :func:`replacing`."""
    with replacing(path, mode=mode) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: Path | str, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through :func:`replacing`."""
    return write_bytes(path, text.encode())


def check_writable(directory: Path | str, option: str = "--out") -> Path:
    """Create ``directory`` if needed and prove a file can be created in it, before anything
    runs: raise :class:`OutputError` naming ``option`` and the directory otherwise."""
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=d, prefix=".pac-probe-"):
            pass
    except OSError as exc:
        raise output_error(d, exc, f"{option} is not writable") from None
    return d
