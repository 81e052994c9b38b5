"""docs/cli.md is what scripts/gen_cli_docs.py makes of the current parsers (re-run it after a change)."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# argparse's help layout changes between Python versions; the file is generated with 3.11
@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="docs/cli.md is generated with Python 3.11")
def test_cli_reference_is_up_to_date():
    render = runpy.run_path(str(ROOT / "scripts" / "gen_cli_docs.py"))["render"]
    text = render()
    assert "## grbo reproduce" in text and "--jobs JOBS" in text
    assert text == (ROOT / "docs" / "cli.md").read_text(), "docs/cli.md is stale: run python scripts/gen_cli_docs.py"
