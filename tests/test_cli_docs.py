"""docs/cli.md is what scripts/gen_cli_docs.py makes of the current parsers (re-run it after a change)."""

from __future__ import annotations

import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_cli_reference_is_up_to_date():
    render = runpy.run_path(str(ROOT / "scripts" / "gen_cli_docs.py"))["render"]
    text = render()
    assert "## grbo reproduce" in text and "--jobs JOBS" in text
    assert text == (ROOT / "docs" / "cli.md").read_text(), "docs/cli.md is stale: run python scripts/gen_cli_docs.py"
