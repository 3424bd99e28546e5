"""Which software produced a result: the package version and, in a git checkout, the commit.

A summary, a report and a recording name them so a result can be traced to the code that
made it. Imports nothing of hilbridge (every layer may use it; ``bridge.__version__`` is this
module's).
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

#: The package's version (``bridge.__version__``, ``hilbridge --version``).
__version__ = "0.1.0"

#: The checkout this package was imported from (a git work tree when installed with ``pip -e``).
_SOURCE_DIR = Path(__file__).resolve().parent


@functools.cache
def git_commit() -> str:
    """The commit of the source checkout (``+dirty`` with uncommitted changes to tracked files),
    or ``"unknown"`` outside a git work tree (an installed wheel)."""
    try:
        head = subprocess.run(["git", "-C", str(_SOURCE_DIR), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_SOURCE_DIR), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}+dirty" if dirty else head


def software() -> dict[str, str]:
    """``{"version": "0.1.0", "commit": "<40 hex digits>[+dirty]" | "unknown"}``."""
    return {"version": __version__, "commit": git_commit()}


def software_text() -> str:
    """``hilbridge 0.1.0 (commit 1a2b3c4d5e6f)`` for report headers."""
    commit = git_commit()
    short = commit if commit == "unknown" else commit[:12] + ("+dirty" if commit.endswith("+dirty") else "")
    return f"hilbridge {__version__} (commit {short})"
