"""`python -m vmc_torch.aggregate --table`: the paper's tables from results.json files (hand-made)."""
from __future__ import annotations

import json

from vmc_torch import aggregate, tables


def _run(tmp_path, name, model, by_step, crits=("la", "ma", "mc"), **top):
    d = tmp_path / name
    d.mkdir()
    iso = {c: {"cartesian_mm_by_step": [x + i for x in by_step], "cartesian_mm_median_by_step": [x / 2 for x in by_step],
               "cartesian_mm": {"mean": by_step[1] + i, "p99": 10.0 + i, "std_over_seeds": 0.5},
               "pixel_by_step": [x / 3 for x in by_step], "angle_norm": {"mean": 1.25}, "limit_violations": 0.01 * i,
               "report_step": 1, "robot_moves_per_query": 6.5}
           for i, c in enumerate(crits)}
    (d / "results.json").write_text(json.dumps({"model": model, "n_seeds": 20, "tasks": {"isolated": iso}, **top}))
    return d


def test_table3_rows_with_the_paper_figures(tmp_path):
    sc = _run(tmp_path, "sc", "sc", [6.0, 1.2, 0.2], subclusters={"min": 7, "median": 21, "max": 50})
    ksom = _run(tmp_path, "ksom", "ksom", [70.0, 50.0, 45.0])
    text = tables.table3_markdown([sc, ksom], step=1)
    lines = text.splitlines()
    assert "| sc + LA | 3.83 | 1.20 | 0.60 | 10.00 | 0.50 | 1.22 | 0.40 | 0.83 | 1.25 | 0.0000 | 7-50 (median 21) | 20 |" in lines
    assert "| sc + MA | 3.00 | 2.20 | 0.60 | 11.00 |" in text  # MA: by_step + 1; the paper's 3.0 mm
    assert sum(line.startswith("| Standard SOM (ksom) | 24.93 | 50.00 |") for line in lines) == 1  # la only
    assert "| sc + MC | 8.00 (3.00) | 3.20 (0.60) | 2.20 (0.10) |" in text  # by step: mean (median)


def test_ablation_rows_and_the_aggregate_option(tmp_path, capsys):
    a = _run(tmp_path, "a", "sc", [6.0, 1.2, 0.2, 0.05, 0.03, 0.01], robot_moves_per_sample=39.6)
    text = tables.ablation_markdown([f"all={a}"], step=1)
    row = text.splitlines()[2]
    assert row == "| all | 1.20 | 2.20 | 3.20 | 0.05 | 1.05 | 2.05 | 0.01 | 1.01 | 2.01 | 11.0 | 0.0200 | 39.6 | 6.5 |"
    aggregate.main(["--table", "ablation", f"all={a}"])
    assert capsys.readouterr().out == text
