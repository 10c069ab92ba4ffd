"""The training step of every learner compiles as one graph (fullgraph=True: no graph breaks,
no host syncs) and the compiled step, which takes the written-out forms (linalg.written_out) at
every batch, trains to the eager step's state.

Tracing with fullgraph=True and the aot_eager backend (dynamo + AOTAutograd's functionalised
graph, run by aten) checks every learner in seconds.  Only two tests run inductor (C++ codegen,
~60 s per graph on a cold cache on a 2-core CPU, seconds once inductor's FX graph cache holds
it), marked `needs_inductor` below: sc through Learner.fit(compile=True) as training does (its
graph holds sc_paper's and the plant's), and forked batch workers compiling after their parent.
"""
import contextlib
import os

import pytest
import torch

from vmc_torch.learners import UnitPlant, build_learner
from vmc_torch.learners.compiled import StepRunner, compile_support
from vmc_torch.pipeline import make_training_data, seed_generators
from vmc_torch.plant import Plant

N_STEPS = 200
LEARNERS = ("ksom", "sc_paper", "sc")
# the (only) tests that compile with inductor: real C++ compiles, minutes on a cold cache
needs_inductor = pytest.mark.skipif(compile_support("cpu") is not None,
                                    reason=f"inductor cannot compile here: {compile_support('cpu')}")


@pytest.fixture(scope="module")
def plant64():
    return Plant.default(dtype=torch.float64)


def _setup(plant, name, S=2, n=N_STEPS, **options):
    seeds = list(range(S))
    theta, _, u = make_training_data(plant, seeds, n)
    lr = build_learner(name, S, n, plant.n_joints, "cpu", torch.float64, lattice=[3, 3, 3], **options)
    lr.init_state(seed_generators(seeds, "cpu", 0))
    per = [lr.draw_streams(n, g) for g in seed_generators(seeds, "cpu", 2)]
    streams = {k: torch.stack([p[k] for p in per]) for k in (per[0] if per else {})}
    norm = plant.normaliser
    return lr, UnitPlant(plant, limiter=lr.limiter), norm.u_to_unit(u), norm.theta_to_unit(theta), streams


def _train(lr, up, U, TH, streams, step):
    """fit's loop (prepare_chunk between chunks, run_step's look-ahead), with a given step callable."""
    N, t, nxt = U.shape[1], 0, 0
    while t < N:
        if t == nxt:
            nxt = t + max(1, lr.prepare_chunk(t, N - t))
        lr.run_step(step, torch.tensor(float(t), dtype=lr.dtype), U[:, t], TH[:, t], up, U[:, min(t + 1, N - 1)],
                    **{k: v[:, t] for k, v in streams.items()})
        t += 1
    return lr.state


def _trace(monkeypatch, traced_with="aot_eager"):
    """Learner.fit's StepRunner compiles through compile_function with the backend `traced_with`
    (seconds, not inductor's minutes); compile_function itself runs as it is."""
    import vmc_torch.learners.compiled as compiled

    real = compiled.compile_function
    monkeypatch.setattr(compiled, "compile_function",
                        lambda fn, device, fallback, log=None, backend="inductor", dynamic=False:
                        real(fn, device, fallback, log, backend=traced_with, dynamic=dynamic))


@contextlib.contextmanager
def _written_out_eagerly():
    """Eager code takes the written-out forms the compiled step takes (torch.compiler.is_compiling
    read as True: those forms are plain tensor code): what a step traced with aot_eager (its graph
    run by aten) must give bit for bit."""
    with pytest.MonkeyPatch.context() as m:
        m.setattr(torch.compiler, "is_compiling", lambda: True)
        yield


def _assert_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        err = (a[k].double() - b[k].double()).abs().max().item()
        assert torch.equal(a[k], b[k]), f"{k}: differs by {err:.3g}"


def _assert_close(a, b, tol=1e-5):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].is_floating_point():
            err = (a[k] - b[k]).abs().max().item()
            assert err <= tol, f"{k}: compiled and eager differ by {err:.3g}"
        else:
            assert torch.equal(a[k], b[k]), k


def _assert_within_rounding(ref, got, perturbed):
    """got may differ from ref by no more than 100x what a 1e-15 relative change of the inputs does
    (perturbed: the eager state from those inputs), and 1e-5 at least."""
    assert ref.keys() == got.keys()
    for k, r in ref.items():
        if r.is_floating_point():
            rounding = (r - perturbed[k]).abs().max().item()
            err = (r - got[k]).abs().max().item()
            assert err <= max(1e-5, 100 * rounding), f"{k}: compiled and eager differ by {err:.3g} (rounding: {rounding:.3g})"
        else:
            assert torch.equal(r, got[k]), k


def _assert_matches_eager(name, ref, got, perturbed):
    """A compiled state against the eager one: ksom and sc_paper to 1e-5, sc (whose quadratic RLS
    amplifies rounding) within `_assert_within_rounding` of it; perturbed(): the eager state from
    inputs changed by 1e-15 relative (called for sc only)."""
    if name == "sc":
        _assert_within_rounding(ref, got, perturbed())
    else:
        _assert_close(ref, got)


def _graph_ops(fn, *args):
    """The ops of fn's dynamo graph (fullgraph) for these inputs, as strings, and its outputs."""
    ops = []

    def backend(gm, example_inputs):
        ops.extend(str(n.target) for n in gm.graph.nodes if n.op in ("call_function", "call_method"))
        return gm.forward

    out = torch.compile(fn, fullgraph=True, backend=backend)(*args)
    return ops, out


def _gemm_ops(ops):
    """The GEMM calls among a graph's ops (`_graph_ops`)."""
    return [op for op in ops if "mm" in op or "matmul" in op]


def test_compiled_forward_kinematics_is_the_eager_one(plant64):
    """Robot.position compiled (joint by joint, the batch innermost, for any batch: here 300
    configurations and one) gives the eager fused FK's positions to float64 rounding, over the
    joint range."""
    g = torch.Generator().manual_seed(0)
    lo, hi = plant64.robot.lower, plant64.robot.upper
    theta = lo + (hi - lo) * torch.rand(300, plant64.n_joints, generator=g, dtype=torch.float64)
    for batch in (theta.view(3, 100, -1), theta[:1]):
        torch._dynamo.reset()
        ops, got = _graph_ops(plant64.position, batch)
        assert not _gemm_ops(ops), f"the compiled FK of {tuple(batch.shape)} still calls a GEMM"
        torch.testing.assert_close(got, plant64.position(batch), rtol=0, atol=1e-15)


@pytest.mark.parametrize("rows", (1, 32))
def test_compiled_plant_reads_its_constants_as_few_graph_inputs(plant64, rows):
    """A compiled call pays per input tensor (~3 us each on a 2-core CPU): the plant's image
    theta -> u reads, besides theta, the robot's stacked W [n, 3, 9], b [n, 9] and tip step
    [1, 9], the rig's M, T and one packed tensor for Eq. (2) (not one per joint and per camera
    parameter: 18), and projects as eagerly (one configuration and 32)."""
    torch._dynamo.reset()
    n_inputs = []

    def backend(gm, example_inputs):
        n_inputs.append(len(example_inputs))
        return gm.forward

    theta = torch.zeros(rows, plant64.n_joints, dtype=torch.float64)
    got = torch.compile(plant64.image, fullgraph=True, dynamic=False, backend=backend)(theta)
    assert n_inputs == [7]
    torch.testing.assert_close(got, plant64.image(theta), rtol=0, atol=1e-9)


def test_compiled_symmetric_products_are_the_definition():
    """sc's sym_products (compiled: the products written out; eagerly a matmul with E) is
    sum_km E_pkm a_k b_m in both, for a != b (the fine step's bilinear term) and a = b (phi), for
    any batch (here 3 and 32)."""
    from vmc_torch.learners.sc import quad_index, sym_products

    torch._dynamo.reset()
    E = quad_index(dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(2, 32, 4, generator=g, dtype=torch.float64).unbind(0)
    for x, y in ((a, b), (a, a), (a[:3], b[:3])):
        ops, got = _graph_ops(lambda p, q: sym_products(E, p, q), x, y)
        assert not [op for op in ops if "matmul" in op], "the compiled products still call a GEMM"
        w = torch.einsum("pkm,nk,nm->np", E, x, y)
        torch.testing.assert_close(got, w, rtol=0, atol=1e-15)
        torch.testing.assert_close(sym_products(E, x, y), w, rtol=0, atol=1e-15)
        assert torch.equal(got[:, 1], x[:, 0] * y[:, 1] + x[:, 1] * y[:, 0])  # (0, 1), by hand
        torch._dynamo.reset()


def test_compiled_projection_and_quadratic_derivative_call_no_gemm(plant64):
    """Compiled, the rig's x @ M + T and sc's dphi/dd (d @ E^T) are written out (each was an extern
    GEMM call in every step) and give the eager numbers: the projection to rounding (in float32
    this CPU's addmm gave the same bits), dphi exactly (each sum has at most one nonzero term)."""
    from vmc_torch.learners.sc import QUAD_SCALE, quad_dphi, quad_index

    torch._dynamo.reset()
    g = torch.Generator().manual_seed(2)
    x = 0.2 * torch.randn(40, 3, generator=g, dtype=torch.float64) + torch.tensor([0.4, 0.0, 0.3], dtype=torch.float64)
    ops, got = _graph_ops(plant64.view.camera_points, x)
    assert not _gemm_ops(ops), "the compiled projection still calls a GEMM"
    torch.testing.assert_close(got, plant64.view.camera_points(x), rtol=0, atol=1e-15)
    torch._dynamo.reset()
    E = quad_index(dtype=torch.float64)
    d = torch.randn(10, 4, generator=g, dtype=torch.float64)
    ops, got = _graph_ops(lambda v: quad_dphi(E, v), d)
    assert not _gemm_ops(ops), "the compiled dphi still calls a GEMM"
    assert torch.equal(got, quad_dphi(E, d))
    assert torch.equal(got[:, 1, 0], d[:, 1] / QUAD_SCALE)  # phi_(0,1) = d_0 d_1: d/dd_0 = d_1, by hand
    torch._dynamo.reset()


@pytest.mark.parametrize("name", LEARNERS)
def test_step_is_one_graph_and_matches_eager(plant64, name):
    """fullgraph=True raises on any graph break; over 200 steps (several chunks and windows of 2
    seeds) the compiled step runs the plant's FK by joint (and sc solves the RLS with
    vmc_torch.linalg's written-out Cholesky, its quadratic features written out): it trains to
    the eager state (`_assert_matches_eager`), though not bit for bit (the forms were taken), and
    bit for bit to the state those forms give eagerly."""
    torch._dynamo.reset()
    lr_e, up, U, TH, st = _setup(plant64, name)
    ref = _train(lr_e, up, U, TH, st, lr_e.step)
    lr_c, up, U, TH, st = _setup(plant64, name)
    got = _train(lr_c, up, U, TH, st, torch.compile(lr_c.step, fullgraph=True, dynamic=False, backend="aot_eager"))
    assert any((ref[k] != got[k]).any() for k in ref if ref[k].is_floating_point()), \
        "the compiled step computed as eagerly, bit for bit: the written-out forms were not taken"
    lr_w, up, U, TH, st = _setup(plant64, name)
    with _written_out_eagerly():
        _assert_equal(_train(lr_w, up, U, TH, st, lr_w.step), got)

    def perturbed():
        lr_p, up, U, TH, st = _setup(plant64, name)
        return _train(lr_p, up, U * (1 + 1e-15), TH, st, lr_p.step)

    _assert_matches_eager(name, ref, got, perturbed)


@needs_inductor
def test_fit_compiled_with_inductor_matches_eager(plant64):
    """INDUCTOR (one of two). Learner.fit(compile=True) (inductor, fullgraph) trains sc to the
    eager state.  Its quadratic RLS is a feedback loop that amplifies rounding (inductor fuses and
    reorders sums): a 1e-15 relative change of the inputs alone moves its eager A by ~1e-4 after
    these 200 steps, so compiled and eager may differ by no more than 100x what that input
    rounding does (and 1e-5 at least)."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    lr_e, up, U, TH, st = _setup(plant64, "sc")
    lr_e.fit(U, TH, up, streams=st)
    lr_c, up, U, TH, st = _setup(plant64, "sc")
    counters.clear()
    lr_c.fit(U, TH, up, streams=st, compile=True)
    assert lr_c.compiled, "fit(compile=True) fell back to the eager step"
    assert lr_c.compile_seconds > 0
    # every graph dynamo made is a shape key the runner timed as compiling (none hid in train_seconds)
    assert counters["stats"]["unique_graphs"] == lr_c.compiles, (dict(counters["stats"]), lr_c.compiles)
    lr_p, up, U, TH, st = _setup(plant64, "sc")
    lr_p.fit(U * (1 + 1e-15), TH, up, streams=st)
    _assert_within_rounding(lr_e.state, lr_c.state, lr_p.state)


@pytest.mark.parametrize("name", ("sc_paper", "sc"))
def test_fit_compiles_one_graph_per_window(plant64, name, monkeypatch):
    """fit(compile=True) over 800 steps, several slot windows (chunk and look-ahead): dynamo makes
    exactly one graph per shape key, each timed as compiling (a graph that shared a key, e.g. one
    chosen two ways or with an input given twice, would compile inside train_seconds), and the
    state is, bit for bit, the eager fit's with the written-out forms (traced with aot_eager:
    seconds, not inductor's minutes).  (Against the eager forms only to rounding, and this long a
    run amplifies rounding past any useful bound: a 1e-15 relative change of the inputs moves
    sc_paper's eager A by ~6 after 400 steps; the 200-step test above bounds it.)"""
    import vmc_torch.learners.sc_paper as sc_paper
    from torch._dynamo.utils import counters

    _trace(monkeypatch)
    monkeypatch.setattr(sc_paper, "LOOKAHEAD_MIN_SEEDS", 2)  # 2 seeds look ahead
    torch._dynamo.reset()
    lr_e, up, U, TH, st = _setup(plant64, name, n=800)
    with _written_out_eagerly():
        lr_e.fit(U, TH, up, streams=st)
    lr_c, up, U, TH, st = _setup(plant64, name, n=800)
    counters.clear()
    lr_c.fit(U, TH, up, streams=st, compile=True)
    assert lr_c.compiled and lr_c.looks_ahead() and lr_c.compiles >= 2, lr_c.compiles  # windows of 16 and 32 slots
    assert counters["stats"]["unique_graphs"] == lr_c.compiles, (dict(counters["stats"]), lr_c.compiles)
    _assert_equal(lr_e.state, lr_c.state)


class _Steps:
    """A progress bar that records how many steps each of fit's calls advanced."""

    def __init__(self):
        self.n = []

    def update(self, n):
        self.n.append(n)


@pytest.mark.parametrize("name", LEARNERS)
def test_fit_in_blocks_of_steps_is_the_one_step_fit(plant64, name, monkeypatch):
    """fit(compile=True, steps_per_call=4): blocks of 4 steps in one graph (Learner.steps), each
    chunk cut to a multiple of 4, a block never across a log point (every 50 steps) and the steps
    left over run eagerly: the state and every logged mean are the one-step fit's (traced with
    aot_eager; 203 steps), and every graph is a shape key timed as compiling."""
    from torch._dynamo.utils import counters

    _trace(monkeypatch)
    torch._dynamo.reset()
    runs = {}
    for k in (1, 4):
        lr, up, U, TH, st = _setup(plant64, name, n=203)
        logged, bar = [], _Steps()
        counters.clear()
        lr.fit(U, TH, up, streams=st, compile=True, steps_per_call=k, progress=bar, log_every=50,
               on_log=lambda t, means: logged.append((t, {m: v.clone() for m, v in means.items()})))
        assert lr.compiled and not lr.looks_ahead()
        assert counters["stats"]["unique_graphs"] == lr.compiles, (dict(counters["stats"]), lr.compiles)
        runs[k] = lr, logged, bar.n
    (lr1, log1, n1), (lr4, log4, n4) = runs[1], runs[4]
    assert n1 == [1] * 203 and sum(n4) == 203 and set(n4) == {1, 4}
    assert 4 * n4.count(4) >= 150, n4  # most steps ran in blocks
    assert [t for t, _ in log4] == [t for t, _ in log1] == [50, 100, 150, 200, 203]
    for (_, a), (_, b) in zip(log1, log4):
        _assert_close(a, b)
    _assert_close(lr1.state, lr4.state)


def test_a_second_fit_reuses_the_first_fits_graphs(plant64, monkeypatch):
    """Each fit makes a StepRunner (and a torch.compile) of its own; dynamo's cache, on the step's
    code with the same backend, serves the next fit of the process: it traces nothing again."""
    from torch._dynamo.utils import counters

    _trace(monkeypatch)
    torch._dynamo.reset()
    lr, up, U, TH, st = _setup(plant64, "ksom", n=60)
    counters.clear()
    lr.fit(U[:, :30], TH[:, :30], up, compile=True)
    graphs = counters["stats"]["unique_graphs"]
    lr.fit(U[:, 30:], TH[:, 30:], up, compile=True, t_offset=30)
    assert lr.compiled and graphs >= 1 and counters["stats"]["unique_graphs"] == graphs


def test_steps_per_call_must_be_a_positive_integer():
    from vmc_torch.errors import ConfigError
    from vmc_torch.learners.compiled import STEPS_PER_CALL, check_steps_per_call

    assert check_steps_per_call(0) == STEPS_PER_CALL == 1 and check_steps_per_call(3) == 3
    for bad in (-1, 2.5, True, "4"):
        with pytest.raises(ConfigError, match="steps_per_call must be an integer >= 1"):
            check_steps_per_call(bad)


def test_step_runner_books_one_compile_per_new_key():
    """A step whose graph bakes in a Python value that its shape key follows: each key runs its
    own graph (x 2, x 3, x 2 again), and only the first call under each key is booked as
    compiling (2 compiles in 5 calls)."""
    torch._dynamo.reset()
    cfg = {"scale": 2.0}

    def step(x):
        return x * cfg["scale"]

    x = torch.ones(3)
    runner = StepRunner(step, lambda: cfg["scale"], compile=True, device="cpu", backend="eager")
    assert runner.compiled
    assert runner(x).tolist() == [2.0] * 3 and runner(x).tolist() == [2.0] * 3
    cfg["scale"] = 3.0
    assert runner(x).tolist() == [3.0] * 3 and runner(x).tolist() == [3.0] * 3
    cfg["scale"] = 2.0  # both graphs cached: each key runs its own
    assert runner(x).tolist() == [2.0] * 3
    assert runner.compiles == 2 and runner.compile_seconds > 0


def test_step_runner_goes_on_eagerly_where_the_compiler_fails(capsys):
    """A step fullgraph=True cannot trace (a branch on a tensor's value): the first call returns
    the eager step's result, says so in one line, and every later call runs eagerly."""
    torch._dynamo.reset()

    def step(x):
        return x + 1 if x.sum() > 0 else x - 1

    runner = StepRunner(step, lambda: 0, compile=True, device="cpu", backend="eager")
    assert runner(torch.ones(2)).tolist() == [2.0, 2.0]
    assert not runner.compiled and runner.compiles == 0
    assert runner(-torch.ones(2)).tolist() == [-2.0, -2.0]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("compile=true: torch.compile failed (")
    assert err[0].endswith("; training runs the eager step"), err


def test_step_runner_falls_back_without_a_compiler(monkeypatch, capsys):
    """No compiler: one line on stderr, and the eager step runs."""
    import vmc_torch.learners.compiled as compiled

    monkeypatch.setattr(compiled, "compile_support", lambda device: "no C++ compiler (test)")
    runner = StepRunner(lambda x: x + 1, lambda: 0, compile=True, device="cpu")
    assert not runner.compiled and runner(1) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["compile=true: no C++ compiler (test); training runs the eager step"]


def test_step_runner_books_the_compilers_set_up_as_compile_seconds(monkeypatch):
    """Setting the compiler up (its import: ~2.6 s once a process on a 2-core CPU) is compile time,
    apart from the training time; eager and a fallback book none."""
    import time

    import vmc_torch.learners.compiled as compiled

    def slow_set_up(fn, *args, **kwargs):
        time.sleep(0.05)
        return fn

    monkeypatch.setattr(compiled, "compile_function", slow_set_up)
    assert StepRunner(lambda x: x + 1, lambda: 0, compile=True, device="cpu").compile_seconds >= 0.05
    assert StepRunner(lambda x: x + 1, lambda: 0, compile=False, device="cpu").compile_seconds == 0.0
    monkeypatch.setattr(compiled, "compile_function", lambda *a, **k: time.sleep(0.05))  # no compiler: None
    runner = StepRunner(lambda x: x + 1, lambda: 0, compile=True, device="cpu")
    assert not runner.compiled and runner.compile_seconds == 0.0


def test_batched_fallback_books_no_compile_seconds(monkeypatch):
    """compile=true where the platform has no compiler, seeds in two batches run by two forked
    workers (they inherit the patched check): each runs the eager step and books no compile
    seconds, its in-process set-up included, as StepRunner's fallback books none."""
    import vmc_torch.learners.compiled as compiled
    from vmc_torch import pipeline

    monkeypatch.setattr(compiled, "compile_support", lambda device: "no C++ compiler (test)")
    out = pipeline.train(Plant.default(), {"name": "ksom", "lattice": [3, 3, 3]}, [0, 1, 2, 3], 100, workers=2,
                         seeds_per_batch=2, compile="true")
    assert out.batches == [[0, 1], [2, 3]] and out.workers == 2
    assert out.learner.n_seeds == 4 and not out.compiled
    assert out.compile_seconds == 0.0


def test_compile_auto_compiles_long_runs_only(monkeypatch):
    """compile=auto where a compiler exists: on a cold ledger (inductor's cache does not hold the
    job) for runs of AUTO_COLD_MIN_STEPS steps and more, on a warm one for runs of AUTO_MIN_STEPS
    and more, else off; off without a compiler, however long; true/false as given, warm or not;
    anything else one line naming the value."""
    import vmc_torch.learners.compiled as compiled
    from vmc_torch.errors import ConfigError

    monkeypatch.setattr(compiled, "compile_support", lambda device: None)
    n, cold = compiled.AUTO_MIN_STEPS, compiled.AUTO_COLD_MIN_STEPS
    assert n < cold
    resolve = compiled.resolve_compile
    assert resolve("auto", "cpu", cold) and not resolve("auto", "cpu", cold - 1)
    assert not resolve("auto", "cpu", n) and not resolve("auto", "cpu", n, warm=False)
    assert resolve("auto", "cpu", n, warm=True) and not resolve("auto", "cpu", n - 1, warm=True)
    assert resolve("auto", "cpu", cold, warm=True)
    for warm in (False, True):
        assert resolve(True, "cpu", 1, warm=warm) and resolve("true", "cpu", 1, warm=warm)
        assert not resolve(False, "cpu", 10 * cold, warm=warm) and not resolve("False", "cpu", 10 * cold, warm=warm)
    monkeypatch.setattr(compiled, "compile_support", lambda device: "no C++ compiler (test)")
    assert not resolve("auto", "cpu", 10 * cold) and not resolve("auto", "cpu", 10 * cold, warm=True)
    assert resolve("true", "cpu", 1)  # (compile=true says why it falls back when it compiles: StepRunner)
    with pytest.raises(ConfigError, match=r"^compile must be one of true \| false \| auto, got 'maybe'$"):
        resolve("maybe", "cpu", n)
    # an evaluation's compile: auto is off (a cold compile of the reach costs more than it saves)
    from vmc_torch.config import eval_compile

    assert [eval_compile(v, "compile") for v in ("true", True, "false", False, "auto")] == [True, True, False, False, False]
    with pytest.raises(ConfigError, match=r"^eval.compile must be one of true \| false \| auto, got 'maybe'$"):
        eval_compile("maybe", "eval.compile")


def test_compile_ledger_holds_what_it_recorded(tmp_path, monkeypatch, capsys):
    """CompileLedger: a recorded key is held (one file, no temporary left), another key is not,
    nor the same key in another (an emptied) cache directory; TORCHINDUCTOR_CACHE_DIR moves
    inductor's cache and with it the default ledger; a ledger that cannot be written says so in
    one line and holds nothing."""
    from vmc_torch.learners.compiled import CompileLedger, inductor_cache_dir

    ledger = CompileLedger(str(tmp_path / "ledger"))
    assert not ledger.holds("sc, 10 seeds")
    ledger.record("sc, 10 seeds")
    assert ledger.holds("sc, 10 seeds") and CompileLedger(str(tmp_path / "ledger")).holds("sc, 10 seeds")
    assert not ledger.holds("sc, 9 seeds") and not CompileLedger(str(tmp_path / "other")).holds("sc, 10 seeds")
    assert [p.name for p in (tmp_path / "ledger").iterdir()] == [os.path.basename(ledger.path("sc, 10 seeds"))]
    assert ledger.path("sc, 10 seeds") != ledger.path("sc, 9 seeds")

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    assert inductor_cache_dir() == str(tmp_path / "cache")
    default = CompileLedger.default()
    assert default.directory.startswith(str(tmp_path / "cache")) and not default.holds("sc, 10 seeds")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert inductor_cache_dir() == str(tmp_path / "elsewhere")
    assert CompileLedger.default().directory != default.directory
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    assert inductor_cache_dir() != str(tmp_path / "elsewhere")

    (tmp_path / "a_file").write_text("")
    blocked = CompileLedger(str(tmp_path / "a_file" / "ledger"))  # its directory cannot be made
    capsys.readouterr()
    blocked.record("sc, 10 seeds")
    assert not blocked.holds("sc, 10 seeds")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("compile: the compile ledger was not written ("), err


@needs_inductor
def test_batch_workers_compile_after_the_parent_compiled(tmp_path):
    """INDUCTOR (two of two). Forked batch workers compile in process: inductor's pool of compile
    subprocesses, inherited from a parent that has compiled already, used to hang them (a fresh
    process, with a timeout; the workers' 2-seed batches are shapes the parent did not compile)."""
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(
        "from vmc_torch import pipeline\nfrom vmc_torch.plant import Plant\np = Plant.default()\n"
        "pipeline.train(p, {'name': 'ksom', 'lattice': [3, 3, 3]}, [0], 200, compile='true')\n"
        "out = pipeline.train(p, {'name': 'ksom', 'lattice': [3, 3, 3]}, [0, 1, 2, 3], 200, workers=2,"
        " seeds_per_batch=2, compile='true')\n"
        "print('compiled', out.compiled, out.learner.n_seeds, out.workers)\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "compiled True 4 2"


@pytest.mark.parametrize("name", LEARNERS + ("ibvs",))
def test_reach_is_one_graph_and_matches_eager(plant64, name):
    """The reach (coarse move, fine moves and the learner's reach parts) traces as one graph too:
    no host sync between the moves, so a GPU can run it captured; the traced reach gives the eager
    one's moves (la and ma, 2 fine steps, 24 targets per seed)."""
    if name == "ibvs":  # a few IK and triangulation iterations: the same ops, a smaller unrolled graph
        lr = build_learner("ibvs", 2, 0, plant64.n_joints, "cpu", torch.float64, ik_iters=4, triangulate_iters=3,
                           ik_starts=2)
        lr.set_model(plant64)
        up = UnitPlant(plant64, limiter=lr.limiter)
    else:
        lr, up, U, TH, st = _setup(plant64, name)
        _train(lr, up, U, TH, st, lr.step)
        lr.compact()
    _, _, u = make_training_data(plant64, [7], 24)
    theta_now, _, _ = make_training_data(plant64, [8], 24)
    norm = plant64.normaliser
    u, theta_now = norm.u_to_unit(u).expand(2, -1, -1), norm.theta_to_unit(theta_now).expand(2, -1, -1)
    for criterion in ("la", "ma"):
        reach = lambda u, tc: lr.reach(u, up, criterion, tc, 2)
        ref = reach(u, theta_now)
        got = torch.compile(reach, fullgraph=True, dynamic=False, backend="aot_eager")(u, theta_now)
        for field in ("theta", "x", "outside"):
            a, b = getattr(ref, field), getattr(got, field)
            assert a.shape == b.shape == (3, 2, 24) + a.shape[3:], field
            assert (a.double() - b.double()).abs().max().item() <= 1e-9, f"{criterion} {field}"
        assert (ref.x[-1] - ref.x[0]).abs().max() > 0, "the fine steps moved nothing: the comparison is empty"


def test_compiled_isolated_evaluation_matches_eager(plant64):
    """run_isolated(compile=True): a traced graph per criterion and chunk shape (50 targets in
    chunks of 16: 16, 16, 16, 2), and the errors are the eager ones."""
    from vmc_torch.tasks import isolated_targets, run_isolated

    lr, up, U, TH, st = _setup(plant64, "sc")
    _train(lr, up, U, TH, st, lr.step)
    lr.compact()
    targets = isolated_targets(plant64, 50, torch.Generator().manual_seed(3))
    ref = run_isolated(lr, up, targets, ["la", "ma"], 2, chunk=32)
    torch._dynamo.reset()
    from torch._dynamo.utils import counters

    counters.clear()
    got = run_isolated(lr, up, targets, ["la", "ma"], 2, chunk=32, compile=True, backend="aot_eager")
    assert counters["stats"]["unique_graphs"] == 4, dict(counters["stats"])  # 2 criteria x 2 chunk shapes
    for crit in ("la", "ma"):
        assert got[crit].keys() == ref[crit].keys()
        for k, r in ref[crit].items():
            assert got[crit][k].shape == r.shape, k
            assert (got[crit][k].double() - r.double()).abs().max().item() <= 1e-9, f"{crit} {k}"
    assert ref["la"]["cartesian_mm"].shape == (3, 2, 50)
