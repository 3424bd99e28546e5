"""The ``hilbridge`` command line: argparse only, one module per command (``register(subparsers)``)."""

from __future__ import annotations

from bridge.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
