"""Paper-style tables: aggregation, relative change, safety-critical selection, written files."""

import json

import pytest

from grbo.errors import GrboError
from grbo.evaluation.report import (
    aggregate,
    load_results,
    markdown_table,
    relative_change,
    select_top_fraction,
    write_results,
)


def _rows():
    return [
        {"scenario_id": "a", "collision_rate": 0.50, "realism_meta_metric": 0.70, "kinematic": 0.4,
         "interactive": 0.8, "map_based": 0.9},
        {"scenario_id": "b", "collision_rate": 0.10, "realism_meta_metric": 0.74, "kinematic": 0.5,
         "interactive": 0.7, "map_based": 0.8},
        {"scenario_id": "c", "collision_rate": 0.30, "realism_meta_metric": 0.78, "kinematic": 0.6,
         "interactive": 0.6, "map_based": 0.7},
    ]


def test_aggregate_is_the_mean_over_scenes():
    agg = aggregate(_rows())
    assert agg["collision_rate"] == pytest.approx(0.3)
    assert agg["realism_meta_metric"] == pytest.approx(0.74)
    assert agg["scenes"] == 3
    with pytest.raises(GrboError):
        aggregate([])


def test_relative_change_matches_the_paper_convention():
    # GRBO's headline: 44.1% fewer collisions than the imitation baseline
    assert relative_change(0.559, 1.0) == pytest.approx(-0.441)
    assert relative_change(0.7602, 0.7623) == pytest.approx(-0.0021 / 0.7623)
    assert relative_change(1.0, 0.0) is None


def test_markdown_table_shows_relative_change_against_the_baseline():
    base = {"collision_rate": 0.2, "realism_meta_metric": 0.75, "interactive": 0.8, "map_based": 0.85,
            "kinematic": 0.45, "scenes": 10}
    grbo = dict(base, collision_rate=0.1, realism_meta_metric=0.7425)
    md = markdown_table([("imitation", base), ("grbo", grbo)], baseline=base, title="val")
    line = next(x for x in md.splitlines() if x.startswith("| grbo"))
    assert "0.1000 (-50.0%)" in line
    assert "0.7425 (-1.0%)" in line
    assert "10 scenes" in md


def test_top_fraction_picks_the_most_collision_prone_scenes():
    rows = _rows()
    assert select_top_fraction(rows, 0.34) == ["a"]
    assert select_top_fraction(rows, 0.67) == ["a", "c"]
    assert select_top_fraction(rows, 0.01) == ["a"]  # at least one scene
    with pytest.raises(GrboError):
        select_top_fraction(rows, 0.0)


def test_written_results_round_trip_and_baseline_comparison(tmp_path):
    rows = _rows()
    base = write_results(tmp_path / "base", rows, {"name": "imitation"}, name="imitation")
    better = [dict(r, collision_rate=r["collision_rate"] / 2) for r in rows]
    res = write_results(tmp_path / "new", better, {"name": "grbo"}, baseline=load_results(tmp_path / "base"),
                        name="grbo")
    assert res["relative_to_baseline"]["collision_rate"] == pytest.approx(-0.5)
    assert json.loads((tmp_path / "new" / "metrics.json").read_text())["aggregate"]["collision_rate"] == \
        pytest.approx(0.15)
    csv_lines = (tmp_path / "new" / "per_scene.csv").read_text().splitlines()
    assert len(csv_lines) == 4 and csv_lines[0].startswith("scenario_id")
    table = (tmp_path / "new" / "table.md").read_text()
    assert "| imitation |" in table and "(-50.0%)" in table
    assert base["aggregate"]["scenes"] == 3
    with pytest.raises(GrboError, match="not found"):
        load_results(tmp_path / "missing")
