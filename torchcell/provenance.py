"""Which code made a result: the package's version and, in a git checkout, its commit."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import torchcell

ROOT = Path(__file__).resolve().parent.parent  # the checkout holding torchcell/, if any


def _git(*args: str) -> str | None:
    """``git args`` run in :data:`ROOT`: its output, or ``None`` where git fails. It takes
    no lock a user's git would wait on, and ignores a ``GIT_DIR`` or ``GIT_WORK_TREE`` set
    for another repository."""
    env = {k: v for k, v in os.environ.items() if k not in ("GIT_DIR", "GIT_WORK_TREE")}
    env["GIT_OPTIONAL_LOCKS"] = "0"
    try:
        done = subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10, env=env
        )
    except (OSError, ValueError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def _in_checkout() -> bool:
    """Whether :data:`ROOT` is the top of a git checkout (an installed copy is not)."""
    top = _git("rev-parse", "--show-toplevel")
    return top is not None and Path(top).resolve() == ROOT


def code_version() -> dict:
    """``{"version", "commit", "dirty"}`` of the torchcell being run: the commit of the git
    checkout it is imported from (``None`` where it is not imported from one, such as an
    installed copy) and whether tracked files differ from that commit."""
    if not _in_checkout():
        return {"version": torchcell.__version__, "commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "version": torchcell.__version__,
        "commit": _git("rev-parse", "HEAD"),
        "dirty": None if status is None else bool(status),
    }
