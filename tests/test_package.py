"""The package a user installs: a wheel built from the checkout holds every module and shipped
file, and run from another directory (the checkout off the path) it finds its config, URDF and
D-H table."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# what the build reads; copied, because setuptools builds in the source tree's build/, and two
# xdist workers building from the checkout at once collide there ("No such file or directory")
BUILD_INPUTS = ("pyproject.toml", "setup.py", "README.md", "vmc_torch", "conf", "urdf")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (path,) = out.glob("vmc_torch-*.whl")
    return path


def _shipped_by_the_checkout():
    """Every file the package must carry: its modules, conf/ (as vmc_torch/conf) and urdf/."""
    files = {str(p.relative_to(ROOT)) for p in (ROOT / "vmc_torch").rglob("*.py")}
    files |= {"vmc_torch/conf/" + str(p.relative_to(ROOT / "conf")) for p in (ROOT / "conf").rglob("*.yaml")}
    files |= {"vmc_torch/urdf/" + p.name for p in (ROOT / "urdf").glob("*.urdf")}
    return files


def test_wheel_holds_every_module_and_shipped_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = sorted(_shipped_by_the_checkout() - names)
    assert not missing, f"the wheel lacks {missing}"
    assert "vmc_torch/dh.py" in names and "vmc_torch/learners/sc.py" in names


def test_unpacked_wheel_runs_from_another_directory(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import torch, vmc_torch, pathlib; from vmc_torch.plant import Plant; "
            "from vmc_torch.imperfect import make_true_plant; "
            "assert pathlib.Path(vmc_torch.__file__).is_relative_to(pathlib.Path(r'%s')), vmc_torch.__file__; "
            "p = make_true_plant(Plant.default(), generator=torch.Generator().manual_seed(0)); "
            "print(sorted(p.imperfection['link_delta_mm']))" % site)
    proc = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "['d1', 'd3', 'd5', 'd7']"  # the perturbed D-H offsets of Table I
    proc = subprocess.run([sys.executable, "-m", "vmc_torch.plant", "n_draws=2000"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "mm per pixel" in proc.stdout


def test_the_train_entry_leaves_the_users_environment_as_it_is(tmp_path):
    """No re-exec with allocator tunables: the process that composes the config sees the
    environment it was started with (a string option shows GLIBC_TUNABLES)."""
    base = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}

    def seen(env):
        proc = subprocess.run([sys.executable, "-m", "vmc_torch.train", "--cfg", "job", "--resolve",
                               "dtype=${oc.env:GLIBC_TUNABLES,none}"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return next(line for line in proc.stdout.splitlines() if line.startswith("dtype:"))

    assert seen(base) == "dtype: none"
    assert seen({**base, "GLIBC_TUNABLES": "glibc.malloc.tcache_count=64"}) == "dtype: glibc.malloc.tcache_count=64"

