"""Which code made a result: the package's version and, in a git checkout, its commit."""

from __future__ import annotations

import subprocess
from pathlib import Path

import torchcell

ROOT = Path(__file__).resolve().parent.parent  # the checkout holding torchcell/, if any


def _git(*args: str) -> str | None:
    """``git args`` run in :data:`ROOT`: its output, or ``None`` where git fails."""
    try:
        done = subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_version() -> dict:
    """``{"version", "commit", "dirty"}`` of the torchcell being run: the commit of the git
    checkout it is imported from (``None`` where it is not imported from one, such as an
    installed copy) and whether tracked files differ from that commit."""
    top = _git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != ROOT:
        return {"version": torchcell.__version__, "commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "version": torchcell.__version__,
        "commit": _git("rev-parse", "HEAD"),
        "dirty": None if status is None else bool(status),
    }
