"""glibc allocator tuning (grbo.allocator) and the CLI's --edge-table values."""

from __future__ import annotations

import argparse
import ctypes
import sys

import pytest

from grbo.allocator import tune_malloc
from grbo.cli.options import edge_table_size


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_tune_malloc_applies_on_glibc_and_can_be_switched_off(monkeypatch):
    try:
        has_mallopt = hasattr(ctypes.CDLL("libc.so.6"), "mallopt")
    except OSError:
        has_mallopt = False
    if not has_mallopt:
        pytest.skip("not glibc")
    assert tune_malloc() is True
    monkeypatch.setenv("GRBO_MALLOC_TUNE", "0")
    assert tune_malloc() is False


def test_edge_table_option_values():
    assert edge_table_size("auto") == -1 and edge_table_size("exact") == 0 and edge_table_size("0") == 0
    assert edge_table_size("4096") == 4096
    for bad in ("1", "-3", "many"):
        with pytest.raises(argparse.ArgumentTypeError, match="auto, exact"):
            edge_table_size(bad)
