"""python -m vmc_torch.aggregate: pooled statistics over runs and seeds, differing overrides as
columns, and runs of different plants never averaged together."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from vmc_torch.aggregate import main


def _run(root: Path, name: str, per_seed, overrides, plant="p1", n_train=100, by_step=(9.0, 3.0)):
    d = root / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    block = {"cartesian_mm": {"mean": sum(per_seed) / len(per_seed), "median": 1.0, "per_seed": list(per_seed)},
             "pixel": {"per_seed": [v / 3 for v in per_seed]}, "limit_violations": 0.0, "report_step": 1,
             "cartesian_mm_by_step": list(by_step)}
    (d / "results.json").write_text(json.dumps({"model": "sc", "plant": plant, "n_train": n_train, "n_test": 50,
                                                "tasks": {"isolated": {"la": block}}}))


def _table(out: Path):
    with (out / "aggregate.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_pools_seeds_over_runs_and_splits_by_differing_override(tmp_path):
    _run(tmp_path, "a", [1.0, 3.0], ["seed=0", "model.explore=0"])
    _run(tmp_path, "b", [5.0], ["seed=1", "model.explore=0"], by_step=(7.0, 5.0))
    _run(tmp_path, "c", [10.0, 20.0], ["seed=0", "model.explore=0.05"])
    main([str(tmp_path)])
    rows = [r for r in _table(tmp_path) if r["step"] == "1"]
    by = {r["override model.explore"]: r for r in rows}
    assert set(by) == {"0", "0.05"}  # the seed is averaged over, the explore value is a column
    r = by["0"]
    assert r["runs"] == "2" and r["seeds"] == "3"
    assert float(r["mm_mean"]) == 3.0  # (1 + 3 + 5) / 3: every seed of every run
    assert math.isclose(float(r["mm_std"]), math.sqrt(8 / 3), rel_tol=1e-5)
    # the by-step means are weighted by each run's seeds: (2 * 3 + 1 * 5) / 3 at step 1
    assert math.isclose(float(r["mm_mean_at_step"]), 11 / 3, rel_tol=1e-5)
    assert float(by["0.05"]["mm_mean"]) == 15.0
    assert "| 0.05 |" in (tmp_path / "aggregate.md").read_text()


def test_different_plants_or_protocols_are_not_averaged(tmp_path):
    _run(tmp_path, "a", [1.0], ["seed=0"], plant="p1")
    _run(tmp_path, "b", [3.0], ["seed=1"], plant="p2")
    _run(tmp_path, "c", [5.0], ["seed=2"], plant="p1", n_train=200)
    main([str(tmp_path), "--out", str(tmp_path / "agg")])
    rows = [r for r in _table(tmp_path / "agg") if r["step"] == "0"]
    assert sorted((r["plant"], r["n_train"], float(r["mm_mean"])) for r in rows) == [
        ("p1", "100", 1.0), ("p1", "200", 5.0), ("p2", "100", 3.0)]
