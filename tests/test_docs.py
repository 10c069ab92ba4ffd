"""The documentation against the code: docs/options.md is generated from the options dataclasses
(every learner option has a description; the committed page is the generated one)."""
from __future__ import annotations

from pathlib import Path

from vmc_torch import options_doc
from vmc_torch.learners import LEARNERS

ROOT = Path(__file__).resolve().parents[1]


def test_every_learner_and_tracking_option_has_a_description():
    assert options_doc.missing_descriptions() == []


def test_options_page_lists_every_field_and_is_not_stale():
    page = (ROOT / options_doc.PAGE).read_text()
    for name, cls in LEARNERS.items():
        for field in cls.Options.__dataclass_fields__:
            assert f"`model.{field}`" in page, (name, field)
    assert page == options_doc.render(), "docs/options.md is stale: run python scripts/make_options_doc.py"


def test_descriptions_come_from_the_comments():
    """A trailing comment, a comment block above, inheritance and the "..." continuation."""
    from dataclasses import dataclass

    @dataclass
    class Base:
        a: int = 1  # the a option
        # the b option,
        # on two lines
        b: float = 2.0

    @dataclass
    class Child(Base):
        b: float = 3.0
        c: str = "x"  # ... more about b

    d = options_doc.describe(Child)
    assert d == {"a": "the a option", "b": "the b option, on two lines", "c": "(with `b`) more about b"}


# ------------------------------------------------------------------ every command runs as written
import os  # noqa: E402
import re  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

HYDRA_APPS = {"train": "train", "evaluate": "evaluate", "calibrate": "calibrate", "plant": "plant"}
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def shell_commands(path: Path):
    """[(line number, argv)] of every command in the page's fenced bash blocks (`&&` chains split,
    comments and line continuations handled)."""
    out, block, start = [], None, 0
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.startswith("```"):
            block = [] if block is None and line.strip() in ("```bash", "```sh") else None
            start = n + 1
            continue
        if block is not None:
            block.append(line)
            if not line.rstrip().endswith("\\"):
                for part in " ".join(s.rstrip("\\") for s in block).split("&&"):
                    argv = shlex.split(part, comments=True)
                    if argv:
                        out.append((start, argv))
                block, start = [], n + 1
    return out


def all_commands():
    return [(p.relative_to(ROOT).as_posix(), n, argv) for p in PAGES for n, argv in shell_commands(p)]


def _module_command(argv):
    """('train', [overrides]) for `python -m vmc_torch.<app> ...` (env assignments skipped), else None."""
    while argv and re.match(r"^[A-Z_]+=", argv[0]):
        argv = argv[1:]
    if len(argv) >= 3 and argv[0] in ("python", "python3") and argv[1] == "-m" and argv[2].startswith("vmc_torch."):
        return argv[2].split(".", 1)[1], argv[3:]
    return None


def _first_of_sweeps(overrides):
    """A multirun's overrides with each sweep (a,b / range(n)) replaced by its first value."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides([o for o in overrides if o != "-m"])
    out = []
    for o in parsed:
        if o.is_sweep_override():
            first = next(iter(o.sweep_string_iterator()))
            out.append(f"{o.get_key_element()}={first}")
        else:
            out.append(o.input_line)
    return out


def test_the_pages_have_commands():
    cmds = all_commands()
    apps = {_module_command(a)[0] for _, _, a in cmds if _module_command(a)}
    assert {"train", "evaluate", "plant", "calibrate", "aggregate"} <= apps, apps


@pytest.mark.parametrize("page,line,argv", all_commands(), ids=lambda v: str(v) if not isinstance(v, list) else "")
def test_every_command_composes(page, line, argv):
    """Each `python -m vmc_torch.<app>` command's overrides compose with Hydra's compose API (typed
    schemas: an unknown key or a value of the wrong type fails); scripts named exist."""
    from hydra import compose, initialize_config_dir

    from vmc_torch import config  # noqa: F401  (registers the schemas)
    from vmc_torch.paths import conf_dir

    where = f"{page}:{line}: {' '.join(argv)}"
    mod = _module_command(argv)
    if mod is None:
        for tok in argv:
            if tok.startswith("scripts/"):
                assert (ROOT / tok).is_file(), where
        return
    app, args = mod
    if app == "aggregate":
        from vmc_torch import aggregate  # the flags exist
        flags = [a for a in args if a.startswith("--")]
        assert all(f in ("--out", "--table", "--step") for f in flags), where
        return
    assert app in HYDRA_APPS, where
    overrides = _first_of_sweeps(args)
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        compose(config_name=HYDRA_APPS[app], overrides=overrides, return_hydra_config=True)


TINY = ["data.n_train=300", "eval.n_test=200", "eval.fine_steps=1", "model.lattice=[3,3,3]", "compile=false",
        "log.figures=false", "log.progress=false", "log.tensorboard=false"]


def _run(argv, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *argv[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_the_quick_commands_run(tmp_path):
    """The README's first train and evaluate (task=line) commands as written, run in a fresh
    directory with a tiny protocol appended (n_train 300, a 3x3x3 lattice, 60 points), then
    aggregate on the run: each exits 0 (`python -m vmc_torch.plant` runs in tests/test_cli_plant.py)."""
    pick = {}
    for _, _, argv in all_commands():
        mod = _module_command(argv)
        if mod is None:
            continue
        app, args = mod
        if app == "train" and "train" not in pick and "-m" not in args and any(a.startswith("hydra.run.dir=") for a in args):
            pick["train"] = argv + TINY + ["n_seeds=2"]
        elif app == "evaluate" and "evaluate" not in pick and "task=line" in args:
            pick["evaluate"] = argv + ["task.n_points=60"]
    assert set(pick) == {"train", "evaluate"}, pick
    for app in ("train", "evaluate"):
        proc = _run(pick[app], tmp_path)
        assert proc.returncode == 0, (app, pick[app], proc.stderr[-2000:])
    proc = _run(["python", "-m", "vmc_torch.aggregate", "outputs"], tmp_path)
    assert proc.returncode == 0 and (tmp_path / "outputs" / "aggregate.md").is_file(), proc.stderr[-2000:]


def test_the_python_blocks_run():
    """The README's Python blocks, executed with a tiny protocol (n_train 300, n_test 100)."""
    import torch

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    n = torch.get_num_threads()
    try:
        for code in blocks:
            code = code.replace("n_train=5000", "n_train=300").replace("n_test=1000", "n_test=100")
            scope: dict = {}
            exec(compile(code, "README.md", "exec"), scope)  # noqa: S102
            assert scope["errors"] is not None
    finally:
        torch.set_num_threads(n)
