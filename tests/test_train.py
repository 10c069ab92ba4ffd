"""The training and evaluation entry points: config composition, a tiny end-to-end run, the
results.json schema, determinism of checkpoints, and one-line errors for bad input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from vmc_torch import checkpoint, config  # noqa: F401  (config registers the schemas)
from vmc_torch.paths import conf_dir

TINY = ["data.n_train=400", "eval.n_test=300", "eval.chunk=256", "eval.fine_steps=2", "model.lattice=[3,3,3]",
        "log.every=100", "log.figures=false", "log.progress=false"]


def run(module: str, args, cwd: Path):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_compose_defaults_match_the_paper_protocol():
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train")
        assert cfg.model.name == "sc" and list(cfg.model.lattice) == [7, 7, 7]
        assert cfg.data.n_train == 50_000 and cfg.eval.n_test == 20_000  # §5.2, §5.3.1
        assert cfg.model.K == 1.0 and cfg.n_seeds == 1 and cfg.seed == 0
        ksom = compose(config_name="train", overrides=["model=ksom", "n_seeds=20"])
        assert ksom.model.name == "ksom" and ksom.n_seeds == 20 and ksom.model.limiter is True


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = run("vmc_torch.train", TINY + ["n_seeds=2", "seed=0", f"hydra.run.dir={out}"], out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, proc


def test_train_writes_checkpoint_results_and_tensorboard(tiny_run):
    out, proc = tiny_run
    r = json.loads((out / "results.json").read_text())
    assert r["model"] == "sc" and r["n_seeds"] == 2 and r["n_train"] == 400
    assert r["train_seconds"] > 0 and set(r["subclusters"]) >= {"min", "median", "max"}
    iso = r["tasks"]["isolated"]
    assert set(iso) == {"la", "ma", "mc"}
    la = iso["la"]
    for key in ("cartesian_mm", "pixel", "angle_norm"):
        block = la[key]
        assert set(block) >= {"mean", "median", "p99", "std_over_seeds", "per_seed"}
        assert len(block["per_seed"]) == 2
        assert abs(block["mean"] - sum(block["per_seed"]) / 2) < 1e-6 * max(1.0, block["mean"])
    assert len(la["cartesian_mm_by_step"]) == 3 and 0.0 <= la["limit_violations"] <= 1.0
    # the mean at the reported step (coarse + one fine move) is the by-step mean at index 1
    assert la["cartesian_mm"]["mean"] == pytest.approx(la["cartesian_mm_by_step"][1], rel=1e-5)
    assert (out / "checkpoint.safetensors").is_file()
    assert {p.name for p in (out / "tb").iterdir()} == {"seed_0", "seed_1"}
    assert "tensorboard --logdir" in proc.stdout


def test_same_seed_gives_identical_checkpoints_and_seed_zero_is_a_seed(tiny_run, tmp_path):
    out, _ = tiny_run
    again = run("vmc_torch.train", TINY + ["n_seeds=2", "seed=0", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    a, meta_a = checkpoint.load(out / "checkpoint.safetensors")
    b, _ = checkpoint.load(tmp_path / "checkpoint.safetensors")
    assert meta_a["seeds"] == [0, 1]
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    # seed 0 and seed 1 are different networks
    assert not torch.equal(a["w"][0], a["w"][1])


def test_evaluate_a_trajectory_writes_the_csv(tiny_run, tmp_path):
    out, _ = tiny_run
    proc = run("vmc_torch.evaluate", [f"checkpoint={out / 'checkpoint.safetensors'}", "task=line",
                                      "task.n_points=20", "fine_steps=1", "criterion=la",
                                      f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = (tmp_path / "trajectory_line_la.csv").read_text().splitlines()
    assert rows[0].startswith("seed,point,target_x,target_y,target_z,reached_x,reached_y,reached_z,theta1")
    assert len(rows) == 1 + 2 * 20  # one row per point and seed
    r = json.loads((tmp_path / "results.json").read_text())
    assert len(r["tasks"]["line"]["la"]["cartesian_mm_by_step"]) == 2


def test_evaluate_a_user_csv(tiny_run, tmp_path):
    out, _ = tiny_run
    path = tmp_path / "path.csv"
    path.write_text("x,y,z\n0.0,0.5,0.2\n0.05,0.5,0.2\n0.1,0.5,0.2\n")
    proc = run("vmc_torch.evaluate", [f"checkpoint={out / 'checkpoint.safetensors'}", "task=csv",
                                      f"task.path={path}", "fine_steps=1", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len((tmp_path / "trajectory_csv_ma.csv").read_text().splitlines()) == 1 + 2 * 3


def _assert_one_line_error(proc, *needles):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    last = [ln for ln in proc.stderr.splitlines() if ln.strip()][-1]
    for n in needles:
        assert n in proc.stderr, proc.stderr[-2000:]
    return last


@pytest.mark.parametrize("override,needle", [
    ("model.K=0", "model.K"),
    ("model.lattice=[1,7,7]", "model.lattice"),
    ("data.n_train=0", "data.n_train"),
    ("eval.criteria=[xx]", "'xx'"),
    ("device=cuda", "cuda"),
    ("model.a_init=zeros", "a_init"),
    ("model.eta_w=[0,1]", "model.eta_w"),
    ("eval.compile=maybe", "eval.compile must be one of true | false | auto, got 'maybe'"),
    ("steps_per_call=-1", "steps_per_call must be an integer >= 1"),
    ("steps_per_call=abc", "steps_per_call=abc: Value 'abc' of type 'str' could not be converted to Integer"),
    ("model.limiter=maybe", "model.limiter=maybe: Value 'maybe' is not a valid bool"),
])
def test_train_bad_config_is_one_line(tmp_path, override, needle):
    if override == "device=cuda" and torch.cuda.is_available():
        pytest.skip("a GPU is present")
    proc = run("vmc_torch.train", TINY + [override, f"hydra.run.dir={tmp_path}"], tmp_path)
    last = _assert_one_line_error(proc, needle)
    assert last.startswith("error:"), last


def test_unknown_model_is_refused(tmp_path):
    proc = run("vmc_torch.train", ["model=nosuch", f"hydra.run.dir={tmp_path}"], tmp_path)
    _assert_one_line_error(proc, "nosuch")
    assert proc.stderr.strip().splitlines() == ["error: model 'nosuch' not supported. Available: ibvs, ksom, sc, sc_paper"]
    proc = run("vmc_torch.evaluate", ["checkpoint=x.safetensors", "task=nosuch", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().startswith("error: task 'nosuch' not supported")


def test_bad_checkpoints_are_refused(tiny_run, tmp_path):
    out, _ = tiny_run
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00" * 64)
    proc = run("vmc_torch.evaluate", [f"checkpoint={corrupt}", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert _assert_one_line_error(proc, "corrupt").startswith("error:")
    # another plant: same tensors, fingerprint of a different plant
    tensors, meta = checkpoint.load(out / "checkpoint.safetensors")
    checkpoint.save(tmp_path / "other_plant.safetensors", tensors, {**meta, "plant": "0" * 16})
    proc = run("vmc_torch.evaluate", [f"checkpoint={tmp_path / 'other_plant.safetensors'}",
                                      f"hydra.run.dir={tmp_path}"], tmp_path)
    assert _assert_one_line_error(proc, "another plant").startswith("error:")
    # another lattice: tensors of a 3x3x3 network under a 7x7x7 config
    cfg = dict(meta["config"])
    cfg["model"] = {**cfg["model"], "lattice": [7, 7, 7]}
    checkpoint.save(tmp_path / "other_lattice.safetensors", tensors, {**meta, "config": cfg})
    proc = run("vmc_torch.evaluate", [f"checkpoint={tmp_path / 'other_lattice.safetensors'}",
                                      f"hydra.run.dir={tmp_path}"], tmp_path)
    assert _assert_one_line_error(proc, "shape").startswith("error:")


@pytest.mark.parametrize("content,needle", [
    ("x,y,z\n0.0,0.5,abc\n", "non-numeric"),
    ("0.0,0.5,nan\n", "non-finite"),
    ("0.0,2.5,0.2\n", "outside the workspace"),
])
def test_bad_csv_targets_are_refused(tiny_run, tmp_path, content, needle):
    out, _ = tiny_run
    path = tmp_path / "bad.csv"
    path.write_text(content)
    proc = run("vmc_torch.evaluate", [f"checkpoint={out / 'checkpoint.safetensors'}", "task=csv",
                                      f"task.path={path}", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert _assert_one_line_error(proc, needle).startswith("error:")


def test_evaluate_changes_test_time_options(tiny_run, tmp_path):
    """reach.<option> changes sc's test-time behaviour on a trained checkpoint: with backtracking
    off every reach makes exactly coarse + fine_steps moves; the override is recorded."""
    out, _ = tiny_run
    ck = f"checkpoint={out / 'checkpoint.safetensors'}"
    proc = run("vmc_torch.evaluate", [ck, "n_test=200", "fine_steps=3", "reach.backtracks=0", "reach.probe=0",
                                      f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["reach"] == {"backtracks": 0, "probe": 0}
    assert all(v["robot_moves_per_query"] == 4.0 for v in r["tasks"]["isolated"].values())
    proc = run("vmc_torch.evaluate", [ck, "reach.probe=-1", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert _assert_one_line_error(proc, "model.probe").startswith("error:")


@pytest.mark.parametrize("model", ["sc", "ksom"])
def test_seed_shards_in_worker_processes_equal_one_batch(tmp_path, model):
    """workers=2 trains the seeds in two processes and joins them: the same networks as one batch
    (the banks of the shards grow to different capacities: the join pads them). float64, and ksom
    with its limiter: a batch of 1 rounds differently from a batch of 3, and ksom's unlimited
    self-motion drift amplifies any last-bit difference."""
    states = []
    extra = ["model.limiter=true"] if model == "ksom" else ["model.capacity=4"]
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        proc = run("vmc_torch.train", TINY + extra + [f"model={model}", "n_seeds=3", f"workers={workers}", "dtype=float64",
                                                      "eval.n_test=50", f"hydra.run.dir={out}"], tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        states.append(checkpoint.load(out / "checkpoint.safetensors")[0])
        r = json.loads((out / "results.json").read_text())
        assert r["n_seeds"] == 3 and len(r["tasks"]["isolated"]["la"]["cartesian_mm"]["per_seed"]) == 3
        assert r["compile_seconds"] == 0.0  # eager (400 steps: compile=auto is off), sharded or not
    assert states[0].keys() == states[1].keys()
    for k in states[0]:
        if states[0][k].is_floating_point():
            torch.testing.assert_close(states[1][k], states[0][k], rtol=0, atol=1e-6)
        else:
            assert torch.equal(states[0][k], states[1][k]), k
    if model == "sc":
        assert states[0]["theta"].shape[2] > 4  # the banks grew


@pytest.mark.parametrize("override,needle", [
    ("model.nosuch=1", "error: model.nosuch is not an option of model=sc. Available: lattice,"),
    ("model.K=1", None),  # sc has K
])
def test_unknown_model_option_is_one_line(tmp_path, override, needle):
    proc = run("vmc_torch.train", ["model=ksom", override, f"hydra.run.dir={tmp_path}"] if needle is None
               else [override, f"hydra.run.dir={tmp_path}"], tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1
    assert lines[0].startswith(needle or "error: model.K is not an option of model=ksom. Available: lattice,")


def test_unknown_reach_option_is_one_line(tiny_run, tmp_path):
    proc = run("vmc_torch.evaluate", [f"checkpoint={tiny_run[0] / 'checkpoint.safetensors'}", "reach.nosuch=1",
                                      f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "error: reach.nosuch is not a test-time option. Available: " + ", ".join(config.ReachConf.__dataclass_fields__)]


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_sweep_writes_one_result_per_job_and_aggregates(tmp_path, launcher):
    """-m seed=0,1 with a launcher: one results.json per job, gathered by vmc_torch.aggregate."""
    sweep = tmp_path / "sweep"
    proc = run("vmc_torch.train", ["-m"] + TINY + ["seed=0,1", f"hydra/launcher={launcher}", f"hydra.sweep.dir={sweep}",
                                          "log.tensorboard=false", "eval.criteria=[la]"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = sorted(sweep.rglob("results.json"))
    assert len(results) == 2 and {json.loads(p.read_text())["seeds"][0] for p in results} == {0, 1}
    proc = run("vmc_torch.aggregate", [str(sweep)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = (sweep / "aggregate.md").read_text()
    assert "| sc | isolated | la |" in table and "| 2 | 2 |" in table  # 2 runs, 2 seeds pooled
