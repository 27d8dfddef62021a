"""The security profile's certificates as ``pac certs`` makes them (pac/cli/certs.py), for
every tier's tests: :func:`certs_args` parses a ``pac certs`` command line, :func:`issue_certs`
runs the one a secure loop needs."""

from __future__ import annotations

import argparse
import contextlib
import io
from collections.abc import Sequence
from pathlib import Path

from pac.cli import certs as certs_command


def certs_args(*argv: str) -> argparse.Namespace:
    """``pac certs ARGV``, parsed."""
    p = argparse.ArgumentParser(prog="pac certs")
    certs_command.add_arguments(p)
    return p.parse_args(list(argv))


def issue_certs(out: Path, fusion_ids: Sequence[str] = ("a", "b"),
                scenario_name: str = "sim1") -> Path:
    """``pac certs --out OUT --scenario NAME --fusion A,B,...``: the run's certificates (a
    moving bank's: one per slot, ``worker-s<i>``); RuntimeError with its output if it fails."""
    args = certs_args("--out", str(out), "--scenario", scenario_name,
                      "--fusion", ",".join(fusion_ids))
    with contextlib.redirect_stdout(io.StringIO()) as said:  # it lists what it wrote
        code = certs_command.run(args)
    if code != 0:
        raise RuntimeError(f"pac certs --out {out} failed: {said.getvalue()[-500:]}")
    return out
