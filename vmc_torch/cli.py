"""What every entry point shares: Hydra start-up on the shipped conf/, one-line errors, devices."""
from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Callable, Dict

import torch

from .errors import ConfigError, VmcError
from .paths import conf_dir

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def entry_point(config_name: str) -> Callable:
    """`@entry_point("train")` = `@hydra.main` on the shipped conf/ (found from any working
    directory) with bad input reported as one line `error: ...` and exit status 2."""
    import hydra

    from . import config  # noqa: F401  (registers the structured-config schemas)

    def wrap(task: Callable) -> Callable:
        @functools.wraps(task)
        def guarded(cfg):
            try:
                return task(cfg)
            except VmcError as err:
                print(f"error: {err}", file=sys.stderr)
                sys.exit(2)

        run = hydra.main(config_path=str(conf_dir()), config_name=config_name, version_base="1.3")(guarded)

        @functools.wraps(task)
        def checked():
            check_group_choices(sys.argv[1:])
            check_option_keys(sys.argv[1:], config_name)
            check_override_types(sys.argv[1:], config_name)
            return run()

        return checked

    return wrap


def check_group_choices(overrides) -> None:
    """`group=option` for a config group of conf/ (model, robot, camera, plant, task) must name a
    file of that group: one line and exit status 2 instead of Hydra's composition report."""
    for arg in overrides:
        key, eq, value = arg.partition("=")
        group = conf_dir() / key
        if not eq or not key.isidentifier() or not group.is_dir() or "," in value:  # (sweeps: Hydra checks)
            continue
        options = sorted(f.stem for f in group.glob("*.yaml"))
        if value not in options:
            print(f"error: {key} {value!r} not supported. Available: {', '.join(options)}", file=sys.stderr)
            sys.exit(2)


def check_option_keys(overrides, config_name: str) -> None:
    """`model.KEY=...` must name an option of the chosen learner (train), `reach.KEY=...` a
    test-time option of some learner (evaluate): one line and exit status 2 instead of Hydra's
    report.  The learners declare their options (Learner.Options); nothing is listed here."""
    from dataclasses import fields

    from .config import ReachConf
    from .learners import LEARNERS

    choice = _default_choice(config_name, "model")
    for arg in overrides:
        key, eq, value = arg.lstrip("+~").partition("=")
        if key == "model" and eq:
            choice = value
    for arg in overrides:
        key = arg.lstrip("+~").partition("=")[0]
        group, dot, option = key.partition(".")
        if not dot or "." in option:
            continue
        if group == "model" and choice in LEARNERS:
            known = [f.name for f in fields(LEARNERS[choice].Options)] + ["name"]
            what = f"an option of model={choice}"
        elif group == "reach" and config_name == "evaluate":
            known = [f.name for f in fields(ReachConf)]
            what = "a test-time option"
        else:
            continue
        if option not in known:
            print(f"error: {key} is not {what}. Available: {', '.join(known)}", file=sys.stderr)
            sys.exit(2)


def check_override_types(overrides, config_name: str) -> None:
    """A value the structured config cannot take (`model.limiter=maybe` for a bool, `seed=abc`
    for an int): one line and exit status 2 instead of Hydra's report.  The overrides are composed
    once as Hydra will (sweeps, `hydra.` keys and flags are left to Hydra)."""
    if any(a in ("-m", "--multirun") or a.startswith("--") for a in overrides):
        return
    plain = [a for a in overrides if "=" in a and not a.lstrip("+~").startswith(("hydra.", "hydra/"))
             and "," not in a.partition("=")[2]]
    if not plain:  # nothing of the user's to merge: no second composition at start-up
        return
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            compose(config_name=config_name, overrides=plain)
    except (HydraException, OmegaConfBaseException) as err:
        why = [str(e).strip().splitlines()[0] for e in (err, err.__cause__) if e is not None and str(e).strip()]
        print(f"error: {': '.join(why)}", file=sys.stderr)
        sys.exit(2)


def _default_choice(config_name: str, group: str):
    """The option a primary config's defaults list picks for `group` (e.g. train.yaml: model: sc)."""
    import yaml

    path = conf_dir() / f"{config_name}.yaml"
    for entry in (yaml.safe_load(path.read_text()) or {}).get("defaults", []) if path.is_file() else []:
        if isinstance(entry, dict) and group in entry:
            return entry[group]
    return None


def resolve_device(name: str) -> torch.device:
    """'cpu' | 'cuda' | 'cuda:N' -> torch.device, refusing one that is not available here."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device must be cpu or cuda[:N], got {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} is not available (no CUDA device on this machine); use device=cpu")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be cpu or cuda[:N], got {name!r}")
    return device


def resolve_dtype(name: str) -> torch.dtype:
    if name not in DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def start_run(cfg, n_seeds: int = 1):
    """What every entry point does first: -> (device, dtype, run directory).  Sets the torch CPU
    threads: `cfg.threads`, or with 0 one thread for up to 2 seeds (the step's tensors are small,
    extra threads only contend) and every core for a larger batch of seeds; flushes denormals."""
    import os
    from pathlib import Path

    from hydra.core.hydra_config import HydraConfig

    device, dtype = resolve_device(cfg.device), resolve_dtype(cfg.dtype)
    torch.set_num_threads(cfg.threads if cfg.threads > 0 else (1 if n_seeds <= 2 else os.cpu_count() or 1))
    # denormal floats (< 1e-38 in float32, e.g. far neighbourhood weights) are many times slower on
    # CPUs and below any precision this project needs: flush them to zero (x86 with SSE3)
    torch.set_flush_denormal(True)
    return device, dtype, Path(HydraConfig.get().runtime.output_dir)


def print_table(report: Dict, run_dir: Path, task: str = "isolated", tensorboard: bool = True) -> None:
    crits = list(report)
    steps = len(report[crits[0]]["cartesian_mm_by_step"])
    head = "criterion | " + " | ".join(["coarse"] + [f"fine {k}" for k in range(1, steps)])
    print(f"\n{task}: mean Cartesian error (mm) per step, over targets and seeds:")
    print(head)
    for c in crits:
        print(f"{c:9} | " + " | ".join(f"{v:8.2f}" for v in report[c]["cartesian_mm_by_step"]))
    print(f"\nrun directory: {run_dir}")
    if tensorboard:
        print(f"TensorBoard:   tensorboard --logdir {run_dir / 'tb'}")
