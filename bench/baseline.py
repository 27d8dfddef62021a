"""A benchmark's baseline: the same code at an earlier commit, never a pasted copy.

``checkout(rev)`` adds a detached git worktree of ``rev`` in a temporary directory and removes
it afterwards; ``module(file, name)`` loads one self-contained module of such a tree (a file
that imports nothing of ``pac``) under another name, beside this process's own ``pac``.
``side(tree, ...)`` runs ``bench/side.py`` (the measuring half of a bench) in a fresh
interpreter with ``tree`` first on ``sys.path``, so that ``import pac`` is that tree's
package, and returns what it printed (JSON). A bench runs the same side for the baseline's tree
and for the working tree (``report.ROOT``), alternating, so that both see the same load and
neither shares a process with the other's modules.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import util
from pathlib import Path
from types import ModuleType
from typing import Any

import report

#: The commit the codec before msgspec (``pac/wire.py``) and the engine before the per-tick
#: precomputation (``pac/simulate.py``) were last at: the parent of 095ba5b ("wire: msgspec
#: wire structs ...") and of 50fcaa5's engine change.
DEFAULT_REV = "b6b757e7cf4a2311129e4f7d4214d7582e1e1be0"
SIDE = report.BENCH / "side.py"


def git(*args: str) -> str:
    out = subprocess.run(["git", "-C", str(report.ROOT), *args], check=True,
                         capture_output=True, text=True)
    return out.stdout.strip()


@contextmanager
def checkout(rev: str) -> Iterator[Path]:
    """A detached worktree of ``rev`` (any name git resolves to a commit) in a temporary
    directory, removed (with its git bookkeeping) when the block ends."""
    try:
        sha = git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError:
        raise SystemExit(f"--baseline {rev!r}: not a commit of this repository") from None
    tmp = Path(tempfile.mkdtemp(prefix="pac_baseline_"))
    tree = tmp / sha[:12]
    git("worktree", "add", "--detach", "--quiet", str(tree), sha)
    try:
        yield tree
    finally:
        git("worktree", "remove", "--force", str(tree))
        shutil.rmtree(tmp, ignore_errors=True)


def describe(rev: str) -> str:
    """``rev`` as its short hash, for the printed tables and the docs."""
    return git("rev-parse", "--short", f"{rev}^{{commit}}")


def side(tree: Path, *args: str) -> Any:
    """``bench/side.py ARGS`` run with ``tree``'s ``pac``; its stdout as JSON."""
    env = os.environ | {"PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, str(SIDE), *args], env=env, cwd=tree,
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"bench/side.py {' '.join(args)} in {tree} failed "
                           f"(exit {out.returncode}):\n{out.stderr}")
    return json.loads(out.stdout)


def module(file: Path, name: str) -> ModuleType:
    """The module in ``file`` (of a baseline's tree; it must import nothing of ``pac``, which
    is this process's own) loaded as ``name``."""
    spec = util.spec_from_file_location(name, file)
    if spec is None or spec.loader is None:
        raise RuntimeError(f"{file}: not a Python module")
    mod = util.module_from_spec(spec)
    sys.modules[name] = mod  # its dataclasses and generics look their module up by name
    spec.loader.exec_module(mod)
    return mod
