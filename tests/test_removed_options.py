"""Options measured and not kept (Learner.REMOVED_OPTIONS): a checkpoint that stored one at the
value whose behaviour stayed loads and answers the same; any other value is refused in one line
naming the option."""
from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from vmc_torch import config, pipeline  # noqa: F401  (config registers the schemas)
from vmc_torch.errors import CheckpointError
from vmc_torch.learners import LEARNERS
from vmc_torch.paths import conf_dir


def _trained(model: str):
    """A tiny trained `model` network, its plant and its run's config (plain)."""
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = OmegaConf.to_container(compose(config_name="train", overrides=[
            f"model={model}", "model.lattice=[3,3,3]", "data.n_train=100"]), resolve=True)
    plant = pipeline.make_plant(cfg["robot"], cfg["camera"], cfg.get("plant", {}))
    return pipeline.train(plant, cfg["model"], seeds=[0], n_train=100).learner, plant, cfg


@pytest.mark.parametrize("model", ["sc", "ksom"])
def test_removed_options_load_at_the_kept_value_and_are_refused_otherwise(tmp_path, model):
    removed = LEARNERS[model].REMOVED_OPTIONS
    assert removed, f"{model} declares no removed option"
    learner, plant, cfg = _trained(model)

    def saved(name, extra):  # the checkpoint, its stored config holding `extra` options too
        path = tmp_path / f"{name}.safetensors"
        pipeline.save(path, learner, plant, [0], {**cfg, "model": {**cfg["model"], **extra}})
        return path

    loaded = pipeline.load(saved("kept", {k: 7 if v is None else v for k, v in removed.items()}))
    u = torch.rand(1, 16, 4, generator=torch.Generator().manual_seed(0)) * 1.6 - 0.8
    theta_a, _ = learner.query(u, "ma", None)
    theta_b, _ = loaded.learner.query(u, "ma", None)
    torch.testing.assert_close(theta_a, theta_b, rtol=0, atol=0)
    for key, kept in removed.items():
        if kept is None:  # any value loads
            continue
        other = (not kept) if isinstance(kept, bool) else kept + 1
        with pytest.raises(CheckpointError, match=f"model.{key}=") as err:
            pipeline.load(saved(key, {key: other}))
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("model", sorted(LEARNERS))
def test_removed_options_are_not_options(model):
    cls = LEARNERS[model]
    names = {f for f in cls.Options.__dataclass_fields__}
    assert not names & set(cls.REMOVED_OPTIONS)
