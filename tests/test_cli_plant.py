"""`python -m vmc_torch.plant`: a default run, and bad input that must end in one line
`error: ...` naming the bad value, a non-zero exit and no traceback.

All runs are started at once (each is mostly Python/torch start-up) and collected by the tests,
so the file takes a few interpreter start-ups, not eight, of wall time. Each child runs torch with
one thread (OMP_NUM_THREADS=1): eight concurrent children with a thread per core each would
oversubscribe the CPU, and torch's OpenMP ops then slow down many times."""
from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
import torch

MALFORMED = '<?xml version="1.0"?>\n<robot name="broken"><link name="a"/><joint name=\n'

CASES = {
    # name: (overrides, substrings the last stderr line must contain)
    "missing_urdf": (["robot.urdf=/nonexistent.urdf"], ["/nonexistent.urdf"]),
    "malformed_urdf": (["robot.urdf={tmp}/broken.urdf"], ["broken.urdf", "malformed"]),
    "unknown_end_link": (["robot.end_link=nope"], ["'nope'", "end link"]),
    "negative_f": (["camera.cameras.0.f=-1"], ["f must be > 0", "-1"]),
    "zero_width": (["camera.cameras.0.width=0"], ["width", "got 0"]),
    "zero_draws": (["n_draws=0"], ["n_draws", "got 0"]),
    "cuda_missing": (["device=cuda"], ["'cuda'"]),
}


def _command(overrides):
    return [sys.executable, "-m", "vmc_torch.plant", "n_draws=2000", *overrides]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_plant")
    (tmp / "broken.urdf").write_text(MALFORMED)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HYDRA_FULL_ERROR="")
    env.pop("HYDRA_FULL_ERROR")
    jobs = {"default": subprocess.Popen(_command([]), cwd=tmp, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, env=env)}
    for name, (overrides, _) in CASES.items():
        args = [o.replace("{tmp}", str(tmp)) for o in overrides]
        jobs[name] = subprocess.Popen(_command(args), cwd=tmp, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, env=env)
    out = {}
    try:
        for name, p in jobs.items():
            stdout, stderr = p.communicate(timeout=120)
            out[name] = (p.returncode, stdout, stderr)
    finally:
        for p in jobs.values():
            if p.poll() is None:
                p.kill()
    out["tmp"] = tmp
    return out


def test_default_run(runs):
    rc, stdout, stderr = runs["default"]
    assert rc == 0, stderr
    assert "Traceback" not in stderr
    m = re.search(r"([0-9.]+) mm/px", stdout)
    assert m, stdout
    mm = float(m.group(1))
    assert 2.5 < mm < 4.0  # default rig: 3.16 mm/px at the box centre (Table III: ~3.1)
    m = re.search(r"([0-9.]+) % of 2000", stdout)
    assert m, stdout
    pct = float(m.group(1))
    assert 1.0 < pct < 6.0  # about 3 % of uniform joint draws land in the box and both images
    assert "joint7" in stdout and "held at 0" in stdout
    assert "sample_workspace(50000)" in stdout
    # the run writes nothing into the working directory (hydra.run.dir: ., no output subdir)
    assert sorted(p.name for p in runs["tmp"].iterdir()) == ["broken.urdf"]


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_one_line_error(runs, name):
    if name == "cuda_missing" and torch.cuda.is_available():
        pytest.skip("a CUDA device is available here")
    rc, stdout, stderr = runs[name]
    assert rc != 0, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert lines, f"no message on stderr (rc={rc}); stdout: {stdout}"
    last = lines[-1]
    assert last.startswith("error:"), stderr
    for s in CASES[name][1]:
        assert s in last, f"{s!r} not in {last!r}"
    assert "nan" not in stdout.lower()
