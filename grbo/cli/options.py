"""Command-line options shared by several subcommands."""

from __future__ import annotations

import argparse

from grbo.constants import AUTO_TABLE, is_edge_table_size


def edge_table_size(text: str) -> int:
    """``auto`` (verified tables, AUTO_TABLE), ``exact`` or 0, or a table size N >= 2."""
    word = text.strip().lower()
    if word == "auto":
        return AUTO_TABLE
    if word == "exact":
        return 0
    try:
        n = int(word)
    except ValueError:
        n = 1
    if not is_edge_table_size(n) or n == AUTO_TABLE:  # -1 is spelled "auto"
        raise argparse.ArgumentTypeError(f"--edge-table {text!r}: give auto, exact (0) or a size >= 2")
    return n


def add_edge_table(p: argparse.ArgumentParser, what: str = "rollouts") -> None:
    """``--edge-table auto|exact|N`` for an engine's edge-embedding lookup tables (default auto)."""
    p.add_argument("--edge-table", type=edge_table_size, default=AUTO_TABLE, metavar="auto|exact|N",
                   help=f"edge embeddings of the {what}: auto (default) reads them from lookup tables verified "
                        "to match the exact embedding (logits within ~1e-5 of their spread; exact evaluation "
                        "if no table is that close), exact evaluates every edge, N uses N-point tables "
                        "unchecked (1024: token probabilities within ~3e-5 on a trained nano)")
