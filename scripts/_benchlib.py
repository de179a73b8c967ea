"""Helpers shared by the benchmark scripts (run as `python scripts/bench_*.py`, which puts
this folder on sys.path)."""
from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit() -> str | None:
    """Short HEAD commit of the checkout, '+dirty' when tracked files changed."""
    try:
        here = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else None
    except Exception:  # noqa: BLE001 - metadata only
        return None
