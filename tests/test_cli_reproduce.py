"""``grbo reproduce`` options: the extra GRBO runs (beta sweep, seeds) can be set or switched off."""

from __future__ import annotations

import pytest

from grbo.cli.cmd_reproduce import _numbers
from grbo.cli.main import main
from grbo.errors import ConfigError
from grbo.experiments.profiles import get_profile


def test_small_profile_runs_a_beta_sweep_and_two_more_seeds():
    p = get_profile("small")
    assert p.beta_sweep == (0.01, 0.03, 0.3) and p.grbo_seeds == (1, 2)


def test_number_lists_parse_and_empty_means_none():
    assert _numbers("0.01, 0.3", float, "--beta-sweep") == (0.01, 0.3)
    assert _numbers("", int, "--grbo-seeds") == ()
    with pytest.raises(ConfigError, match="--grbo-seeds '1,x'"):
        _numbers("1,x", int, "--grbo-seeds")


def test_bad_list_is_one_clear_error(tmp_path, capsys):
    assert main(["reproduce", "--profile", "smoke", "--out", str(tmp_path / "r"), "--beta-sweep", "0.1,abc"]) == 2
    assert "--beta-sweep '0.1,abc'" in capsys.readouterr().err
    assert not (tmp_path / "r" / "stages").exists()  # nothing ran


def test_jobs_below_one_is_refused_before_anything_runs(tmp_path, capsys):
    assert main(["reproduce", "--profile", "smoke", "--out", str(tmp_path / "r"), "--jobs", "0"]) == 2
    assert "--jobs 0: need at least 1" in capsys.readouterr().err
    assert not (tmp_path / "r" / "stages").exists()
