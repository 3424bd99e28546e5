"""What the tools that regenerate the documentation's figures share: where they write, progress.

A doc tool (``python tools/feed_drive_report.py``, ``python tools/daq_capture_demo.py``,
``python -m bridge.experiments.large_groove_figures``) writes into ``out/<tool>/`` under the
current directory, so running a documented command never changes a tracked file;
``--write-docs`` writes into the checkout's ``docs/img/`` instead (what a commit that updates
the documentation does). Slow steps show a progress bar on stderr.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from tqdm import tqdm

from protocols.errors import HilbridgeError

#: The checkout's documentation figures (only in a source checkout, not in an installed wheel).
DOCS_IMG = Path(__file__).resolve().parents[2] / "docs" / "img"

T = TypeVar("T")


class DocToolError(HilbridgeError, ValueError):
    """A doc tool cannot write where it was asked to."""


def add_output_args(ap: argparse.ArgumentParser, tool: str) -> None:
    """``--out DIR`` (default ``out/<tool>``) and ``--write-docs``."""
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--out", type=Path, default=Path("out") / tool, metavar="DIR",
                   help=f"directory of the figures and numbers (default out/{tool})")
    g.add_argument("--write-docs", action="store_true",
                   help=f"write the figures into the documentation ({DOCS_IMG}) instead: what a commit that "
                        "updates the docs does")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")


def output_dir(args: argparse.Namespace) -> Path:
    """Where the figures go (created): ``docs/img`` with ``--write-docs``, else ``--out``."""
    if args.write_docs:
        if not DOCS_IMG.is_dir():
            raise DocToolError(f"--write-docs: {DOCS_IMG} does not exist (run from a source checkout), "
                               "or use --out DIR")
        return DOCS_IMG
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def progress(items: Iterable[T], desc: str, total: int | None = None, *, quiet: bool = False,
             unit: str = "run") -> Iterator[T]:
    """``items`` with a progress bar on stderr (one step per item)."""
    yield from tqdm(items, desc=desc, total=total, unit=unit, file=sys.stderr, disable=quiet)
