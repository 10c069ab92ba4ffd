"""model=ibvs, the model-based reference: triangulation, the model's image Jacobian, DLS IK
with the criteria it supports, and deployment on the imperfect plant from the command line."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from vmc_torch import pipeline
from vmc_torch.errors import ConfigError
from vmc_torch.learners import UnitPlant, build_learner
from vmc_torch.plant import Plant
from vmc_torch.tasks import isolated_targets

F64 = torch.float64


@pytest.fixture(scope="module")
def setup():
    plant = Plant.default(dtype=F64)
    run = pipeline.train(plant, {"name": "ibvs"}, [0], 10)
    targets = isolated_targets(plant, 200, torch.Generator().manual_seed(5))
    return plant, run, targets


def test_trains_in_zero_time_on_no_data(setup):
    _, run, _ = setup
    assert run.train_seconds == 0.0 and run.data_seconds == 0.0 and run.learner.state == {}
    assert float(run.learner.robot_moves_per_sample.sum()) == 0.0


def test_triangulation_recovers_the_point(setup):
    plant, run, t = setup
    x = run.learner.triangulate(plant.normaliser.u_to_unit(t["u"]))
    assert float((x - t["x"]).norm(dim=-1).max()) < 1e-9  # exact model, noise-free pixels: metres


def test_image_jacobian_matches_finite_differences_in_unit_coordinates(setup):
    plant, run, t = setup
    norm = plant.normaliser
    th = norm.theta_to_unit(t["theta_current"][:5])
    J = run.learner.image_jacobian(th)  # [5, 4, 6]
    eps = 1e-6
    cols = []
    for i in range(6):
        d = torch.zeros(6, dtype=F64)
        d[i] = eps
        up = norm.u_to_unit(plant.image(norm.theta_from_unit(th + d)))
        dn = norm.u_to_unit(plant.image(norm.theta_from_unit(th - d)))
        cols.append((up - dn) / (2 * eps))
    torch.testing.assert_close(J, torch.stack(cols, -1), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("criterion", ["la", "ma"])
def test_coarse_ik_reaches_and_fine_steps_keep_it(setup, criterion):
    plant, run, t = setup
    norm = plant.normaliser
    u = norm.u_to_unit(t["u"])[None]
    tc = norm.theta_to_unit(t["theta_current"])[None]
    r = run.learner.reach(u, UnitPlant(plant), criterion, tc, fine_steps=2)
    mm = 1000 * (r.x - t["x"]).norm(dim=-1)  # [3, 1, T]
    # the model is exact here (ma: the null-space pull leaves microns against the damped step)
    assert float(mm[0].median()) < (1e-3 if criterion == "la" else 0.05) and float(mm[0].mean()) < 1.0
    assert float(mm[2].mean()) < 0.1
    assert not bool(r.outside.any())  # inside the limits
    if criterion == "ma":  # the null-space pull: smaller joint norms than the lazy arm's answers
        la = run.learner.reach(u, UnitPlant(plant), "la", tc, fine_steps=0)
        assert float(r.theta[0].norm(dim=-1).mean()) < float(la.theta[0].norm(dim=-1).mean())


def test_copies_keep_the_model(setup):
    """with_options / replicate (sim2real, tracking) carry the plant model along."""
    plant, run, t = setup
    u = plant.normaliser.u_to_unit(t["u"][:3])[None]
    a = run.learner.with_options(damping=0.02).query(u, "la", None)[0]
    b = run.learner.replicate(2).query(u.expand(2, -1, -1), "la", None)[0]
    assert a.shape == (1, 3, 6) and b.shape == (2, 3, 6) and torch.allclose(b[0], b[1])


def test_bad_options_and_criteria_are_one_line():
    with pytest.raises(ConfigError, match="model.damping must be > 0"):
        build_learner("ibvs", 1, 10, damping=0.0)
    with pytest.raises(ConfigError, match="model.lattice is not an option of model=ibvs"):
        build_learner("ibvs", 1, 10, lattice=[3, 3, 3])
    lr = build_learner("ibvs", 1, 10)
    with pytest.raises(ConfigError, match="no plant model"):
        lr.query(torch.zeros(1, 1, 4), "la", None)


def _cli(module, args, cwd):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_ibvs_checkpoint_deployed_on_the_imperfect_plant(tmp_path):
    run_dir = tmp_path / "ibvs"
    proc = _cli("vmc_torch.train", ["model=ibvs", "n_seeds=3", "eval.n_test=100", "eval.fine_steps=3", "log.progress=false",
                                    f"hydra.run.dir={run_dir}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    exact = json.loads((run_dir / "results.json").read_text())["tasks"]["isolated"]["la"]
    assert exact["cartesian_mm_by_step"][0] < 1.0 and exact["cartesian_mm_by_step"][1] < 0.5
    out = tmp_path / "deployed"
    proc = _cli("vmc_torch.evaluate", [f"checkpoint={run_dir / 'checkpoint.safetensors'}", "deploy=imperfect",
                                       "n_test=100", "fine_steps=3", "criterion=la", f"hydra.run.dir={out}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((out / "results.json").read_text())
    assert r["deploy"]["plant"] == "imperfect" and r["deploy"]["link_mm"] == 3.0
    by_step = r["tasks"]["isolated"]["la"]["cartesian_mm_by_step"]
    # the model is off by lab-sized errors: the coarse move misses by millimetres, and servoing on
    # what the true cameras see brings it to the sensor's floor (0.3 px noise, whole pixels)
    assert by_step[0] > 5.0 and by_step[3] < by_step[0] / 3
    assert r["tasks"]["isolated"]["la"]["pixel"]["mean"] < 3.0
    proc = _cli("vmc_torch.evaluate", [f"checkpoint={run_dir / 'checkpoint.safetensors'}", "deploy=nowhere",
                                       f"hydra.run.dir={out}"], tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "error: deploy 'nowhere' not supported. Available: none, imperfect, rendered"]
    proc = _cli("vmc_torch.evaluate", [f"checkpoint={run_dir / 'checkpoint.safetensors'}", "deploy=imperfect",
                                       "imperfect.link_mm=-1", f"hydra.run.dir={out}"], tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "error: imperfect.link_mm must be a finite value >= 0, got -1.0"]
