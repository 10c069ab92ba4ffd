"""Seeds are trained in batches by rule (pipeline.seed_batches: n_seeds and seeds_per_batch only),
and how many processes run them (`workers`) changes no number: the same checkpoint tensors, bit
for bit, from one process or several."""
import pytest
import torch

from vmc_torch import pipeline
from vmc_torch.learners.compiled import compile_support
from vmc_torch.plant import Plant


@pytest.fixture(scope="module")
def plant():
    return Plant.default()


def test_seed_batches_follow_the_rule_only():
    assert pipeline.seed_batches(range(7), 3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert pipeline.seed_batches(range(25)) == [list(range(10)), list(range(10, 20)), list(range(20, 25))]
    assert pipeline.seed_batches(range(4), 0, "cuda") == [[0, 1, 2, 3]]  # a GPU: one batch
    assert pipeline.batch_workers(0, 3, "cpu") == min(3, __import__("os").cpu_count())
    assert pipeline.batch_workers(4, 2, "cpu") == 2 and pipeline.batch_workers(4, 2, "cuda") == 1
    with pytest.raises(Exception, match="seeds_per_batch must be >= 1"):
        pipeline.seed_batches(range(3), -1)


def _train(plant, name, workers, compile="false", n=240):
    run = pipeline.train(plant, {"name": name, "lattice": [3, 3, 3]}, [3, 4, 5, 6], n, workers=workers,
                         seeds_per_batch=2, compile=compile)
    assert run.batches == [[3, 4], [5, 6]] and run.workers == workers
    return run


@pytest.mark.parametrize("name", ("ksom", "sc_paper", "sc"))
def test_workers_change_no_number(plant, name):
    one, two = _train(plant, name, 1), _train(plant, name, 2)
    a, b = one.learner.state_dict(), two.learner.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{name}: {k} differs between workers=1 and workers=2"


def test_provenance_says_how_the_run_was_made(plant):
    run = _train(plant, "ksom", 2)
    p = pipeline.provenance(run, "false")
    assert p["batches"] == [[3, 4], [5, 6]] and p["workers"] == 2 and p["seeds_per_batch"] == 2
    assert p["compiled"] is False and p["torch"] == torch.__version__
    assert p["isa"] == torch.backends.cpu.get_cpu_capability() and p["cpu"]


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
@pytest.mark.parametrize("name", ("ksom", "sc_paper", "sc"))
def test_workers_change_no_number_compiled(plant, name):
    """The compiled step (inductor) too: a batch's graphs are the same in any process."""
    one, two = _train(plant, name, 1, "true"), _train(plant, name, 2, "true")
    assert one.compiled and two.compiled
    a, b = one.learner.state_dict(), two.learner.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{name} compiled: {k} differs between workers=1 and workers=2"


MAP_FORKED = r"""
import os, signal, sys
from vmc_torch import pipeline
signal.signal(signal.SIGTERM, lambda signum, frame: None)  # a handler that swallows SIGTERM
def where(k):
    return k * k, signal.getsignal(signal.SIGTERM) is signal.SIG_DFL, os.getpid() != PARENT
PARENT = os.getpid()
out = pipeline.map_forked(where, [(k,) for k in range(5)], 2)
print([o[0] for o in out], all(o[1] for o in out), all(o[2] for o in out))
"""


def test_map_forked_ends_its_workers_whatever_sigterm_handler_they_inherit():
    # a pool ended by terminate() waited for ever on a worker whose inherited Python-level SIGTERM
    # handler did not end it: the map must return, each worker on the default SIGTERM action
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", MAP_FORKED], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["[0,", "1,", "4,", "9,", "16]", "True", "True"]


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
@pytest.mark.parametrize("name", ("ksom", "sc"))
def test_batch_mates_change_no_number_compiled(plant, name):
    """A seed's compiled network does not depend on the seeds batched with it: seed 5 alone and
    in the batch 3-6 (a kernel's vector body and scalar tail rounded differently, so the rows a
    seed had in the batch chose its arithmetic)."""
    model = {"name": name, "lattice": [3, 3, 3]}
    alone = pipeline.train(plant, model, [5], 400, compile="true")
    mates = pipeline.train(plant, model, [3, 4, 5, 6], 400, seeds_per_batch=4, compile="true")
    assert alone.compiled and mates.compiled
    seed5 = mates.learner.select_seeds([2])
    for lr in (alone.learner, seed5):
        lr.compact()  # banks cut to the seed's own live slots (the batch's capacity is its largest seed's)
    a, b = alone.learner.state_dict(), seed5.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{name} compiled: {k} of seed 5 differs alone and in the batch 3-6"
