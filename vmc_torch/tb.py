"""TensorBoard for a run: one SummaryWriter per seed (tb/seed_<k>) so seeds overlay; figures are
also saved under figures/."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List

import torch


class RunLogger:
    """TensorBoard events of one run directory: tb/seed_<k> for each seed (plain values only)."""

    def __init__(self, run_dir: Path, seeds: List[int], enabled: bool = True):
        self.run_dir, self.seeds, self.enabled = Path(run_dir), list(seeds), enabled
        self.writers = []
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.writers = [SummaryWriter(str(self.run_dir / "tb" / f"seed_{s}")) for s in seeds]

    def train_scalars(self, t: int, means: Dict[str, torch.Tensor], learner) -> None:
        """Per-seed running errors, schedule values and sub-cluster counts at step t."""
        if not self.enabled:
            return
        values = {f"train/{k}": v.tolist() for k, v in means.items()}
        if hasattr(learner, "subcluster_counts"):
            c = learner.subcluster_counts().to(torch.float64)
            values["sc/subclusters_mean"] = c.mean(dim=1).tolist()
            values["sc/subclusters_max"] = c.max(dim=1).values.tolist()
        sched = {f"som/{k}": float(v) for k, v in learner.schedules.values(torch.tensor(float(t))).items()}
        for i, w in enumerate(self.writers):
            for tag, vals in values.items():
                w.add_scalar(tag, vals[i], t)
            for tag, v in sched.items():
                w.add_scalar(tag, v, t)

    def close(self) -> None:
        for w in self.writers:
            w.close()

    def final(self, learner, report: Dict, errors: Dict, hparams: Dict, figures_on: bool = True) -> None:
        """The end of a training run: figures (PNG under figures/, and in TensorBoard), the per-seed
        error by fine step, the sub-cluster histogram and hparams {name: plain value} with the
        isolated errors as hparam/ metrics."""
        from . import figures

        figs = {}
        state = {k: v.detach().cpu() for k, v in learner.state_dict().items()}
        if figures_on and "w" in state:  # a lattice learner
            figs["lattice/input_space"] = figures.lattice_input_space(state["w"][0])
            if "count" in state:
                live = torch.arange(state["theta"].shape[2]) < state["count"][0].unsqueeze(-1)
                figs["lattice/joint_space"] = figures.lattice_joint_space(state["theta"][0][live])
                figs["sc/subcluster_histogram"] = figures.subcluster_histogram(state["count"][0])
            else:
                figs["lattice/joint_space"] = figures.lattice_joint_space(state["theta"][0])
        if figures_on:
            figs["eval/isolated/error_by_step"] = figures.error_by_step(report)
            out = self.run_dir / "figures"
            out.mkdir(exist_ok=True)
            for tag, fig in figs.items():
                figures.save(fig, out / (tag.replace("/", "_") + ".png"), close=False)
        if not self.enabled:
            return
        step = learner.n_train
        for i, w in enumerate(self.writers):
            metrics = {}
            for c, r in report.items():
                metrics[f"hparam/isolated_{c}_mm"] = r["cartesian_mm"]["per_seed"][i]
                for k, v in enumerate(errors[c]["cartesian_mm"].mean(dim=2)[:, i].tolist()):
                    w.add_scalar(f"eval/isolated/{c}/cartesian_mm_by_step", v, k)
            if "count" in state:
                w.add_histogram("sc/subclusters", state["count"][i].to(torch.float64), step)
            if i == 0:
                for tag, fig in figs.items():
                    w.add_figure(tag, fig, step, close=False)
            w.add_hparams({**hparams, "seed": self.seeds[i]}, metrics, run_name=".")
            w.close()
        import matplotlib.pyplot as plt

        for fig in figs.values():
            plt.close(fig)
