"""The training step of every learner compiles as one graph (fullgraph=True: no graph breaks,
no host syncs) and the compiled step trains to the eager step's state.

Tracing with fullgraph=True and the aot_eager backend (dynamo + AOTAutograd's functionalised
graph, run by aten) checks every learner in seconds; inductor (C++ codegen, ~60 s per graph on
a cold cache on a 2-core CPU, seconds once inductor's FX graph cache holds it) runs for sc, whose
graph holds sc_paper's and the plant's, through Learner.fit(compile=True) as training does.
"""
import os

import pytest
import torch

from vmc_torch import linalg
from vmc_torch.learners import UnitPlant, build_learner
from vmc_torch.learners.compiled import GraphCapture, StepRunner, compile_support
from vmc_torch.linalg import UNROLL_MIN_BATCH, register_compile_ops
from vmc_torch.pipeline import make_training_data, seed_generators
from vmc_torch.plant import Plant

N_STEPS = 200
LEARNERS = ("ksom", "sc_paper", "sc")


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


def _trace(backend):
    """compile_function tracing with `backend` (seconds, not inductor's minutes; StepRunner's capture kept)."""
    def trace(fn, device, fallback, log=None, capture=False):
        capturing = GraphCapture.around(backend) if capture else backend
        return torch.compile(fn, fullgraph=True, dynamic=False, backend=capturing)
    return trace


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


@pytest.mark.parametrize("name", LEARNERS)
def test_step_is_one_graph_and_matches_eager(plant64, name, monkeypatch):
    """fullgraph=True raises on any graph break; 200 steps (several chunks and windows) agree to
    1e-5 with every op in its eager form (UNROLL_MIN_BATCH out of reach: sc solves by LAPACK, the
    FK is the fused one); the written-out forms have their own test below."""
    torch._dynamo.reset()
    monkeypatch.setattr(linalg, "UNROLL_MIN_BATCH", 10**9)
    lr_e, up, U, TH, st = _setup(plant64, name)
    ref = _train(lr_e, up, U, TH, st, lr_e.step)
    lr_c, up, U, TH, st = _setup(plant64, name)
    compiled = torch.compile(lr_c.step, fullgraph=True, dynamic=False, backend="aot_eager")
    got = _train(lr_c, up, U, TH, st, compiled)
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
    """Robot.position compiled (for UNROLL_MIN_BATCH configurations or more: joint by joint, the
    batch innermost) gives the eager fused FK's positions to float64 rounding, over the joint range."""
    torch._dynamo.reset()
    g = torch.Generator().manual_seed(0)
    lo, hi = plant64.robot.lower, plant64.robot.upper
    theta = lo + (hi - lo) * torch.rand(300, plant64.n_joints, generator=g, dtype=torch.float64)
    ops, got = _graph_ops(plant64.position, theta.view(3, 100, -1))
    assert not _gemm_ops(ops), "the compiled FK still calls a GEMM"
    torch.testing.assert_close(got.view(300, 3), plant64.position(theta), rtol=0, atol=1e-15)


@pytest.mark.parametrize("rows", (UNROLL_MIN_BATCH - 1, UNROLL_MIN_BATCH))
def test_compiled_plant_reads_its_constants_as_few_graph_inputs(plant64, rows):
    """A compiled call pays per input tensor (~3 us each on a 2-core CPU): the plant's image
    theta -> u reads, besides theta, the robot's stacked W [n, 3, 9], b [n, 9] and tip step
    [1, 9], the rig's M, T and one packed tensor for Eq. (2) (not one per joint and per camera
    parameter: 18), and projects as eagerly (both FK forms)."""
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
    sum_km E_pkm a_k b_m in both, for a != b (the fine step's bilinear term) and a = b (phi)."""
    from vmc_torch.learners.sc import quad_index, sym_products

    torch._dynamo.reset()
    E = quad_index(dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(2, UNROLL_MIN_BATCH, 4, generator=g, dtype=torch.float64).unbind(0)  # written out
    for x, y in ((a, b), (a, a)):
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


@pytest.mark.parametrize("name", ("sc_paper", "sc"))
def test_step_with_the_written_out_forms_matches_eager(plant64, name):
    """2 seeds x a 16-slot window reach UNROLL_MIN_BATCH: the compiled step runs the plant's FK by
    joint (and sc solves the RLS with vmc_torch.linalg's written-out Cholesky, its quadratic
    features written out) and still trains to the eager state: sc_paper to 1e-5, sc to rounding
    (its quadratic RLS amplifies it, see the inductor test below)."""
    torch._dynamo.reset()
    register_compile_ops()
    lr_e, up, U, TH, st = _setup(plant64, name)
    ref = _train(lr_e, up, U, TH, st, lr_e.step)
    assert lr_e.n_seeds * lr_e.slots >= UNROLL_MIN_BATCH
    lr_c, up, U, TH, st = _setup(plant64, name)
    got = _train(lr_c, up, U, TH, st, torch.compile(lr_c.step, fullgraph=True, dynamic=False, backend="aot_eager"))
    assert any((ref[k] != got[k]).any() for k in ref if ref[k].is_floating_point()), \
        "the compiled step computed as eagerly, bit for bit: the written-out forms were not taken"
    if name == "sc_paper":
        _assert_close(ref, got)
        return
    lr_p, up, U, TH, st = _setup(plant64, name)
    _assert_within_rounding(ref, got, _train(lr_p, up, U * (1 + 1e-15), TH, st, lr_p.step))


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
@pytest.mark.parametrize("options", [dict(quadratic=False), {}])
def test_fit_compiled_with_inductor_matches_eager(plant64, options):
    """Learner.fit(compile=True) (inductor, fullgraph; a key's later calls replayed without dynamo)
    trains sc to the eager state: to 1e-5 with the linear RLS. The quadratic RLS (default) is a feedback loop that amplifies rounding (inductor
    fuses and reorders sums): a 1e-15 relative change of the inputs alone moves its eager A by
    ~1e-4 after these 200 steps (linear: 5e-8), so there compiled and eager may differ by no more
    than 100x what that input rounding does (and 1e-5 at least)."""
    torch._dynamo.reset()
    lr_e, up, U, TH, st = _setup(plant64, "sc", **options)
    lr_e.fit(U, TH, up, streams=st)
    lr_c, up, U, TH, st = _setup(plant64, "sc", **options)
    from torch._dynamo.utils import counters

    counters.clear()
    lr_c.fit(U, TH, up, streams=st, compile=True)
    assert lr_c.compiled, "fit(compile=True) fell back to the eager step"
    assert lr_c.compile_seconds > 0
    assert lr_c.direct_calls >= N_STEPS - 2 * lr_c.compiles, lr_c.direct_calls  # inductor's graphs replayed too
    # every graph dynamo made is a shape key the runner timed as compiling (none hid in train_seconds)
    assert counters["stats"]["unique_graphs"] == lr_c.compiles, (dict(counters["stats"]), lr_c.compiles)
    if options.get("quadratic", True) is False:
        _assert_close(lr_e.state, lr_c.state)
        return
    lr_p, up, U, TH, st = _setup(plant64, "sc", **options)
    lr_p.fit(U * (1 + 1e-15), TH, up, streams=st)
    _assert_within_rounding(lr_e.state, lr_c.state, lr_p.state)


@pytest.mark.parametrize("name", ("sc_paper", "sc"))
def test_fit_compiles_one_graph_per_window(plant64, name, monkeypatch):
    """fit(compile=True) over 800 steps, several slot windows (chunk and look-ahead): dynamo makes
    exactly one graph per shape key, each timed as compiling (a graph that shared a key, e.g. one
    chosen two ways or with an input given twice, would compile inside train_seconds), and the
    state is the eager one (traced with aot_eager: seconds, not inductor's minutes)."""
    import vmc_torch.learners.compiled as compiled
    import vmc_torch.learners.sc_paper as sc_paper
    from torch._dynamo.utils import counters

    trace = _trace("aot_eager")
    monkeypatch.setattr(compiled, "compile_function", trace)
    monkeypatch.setattr(linalg, "UNROLL_MIN_BATCH", 10**9)  # the eager forms: the states compare to 1e-5
    monkeypatch.setattr(sc_paper, "LOOKAHEAD_MIN_SEEDS", 2)  # 2 seeds look ahead
    torch._dynamo.reset()
    lr_e, up, U, TH, st = _setup(plant64, name, n=800)
    lr_e.fit(U, TH, up, streams=st)
    lr_c, up, U, TH, st = _setup(plant64, name, n=800)
    counters.clear()
    lr_c.fit(U, TH, up, streams=st, compile=True)
    assert lr_c.compiled and lr_c.looks_ahead() and lr_c.compiles >= 2, lr_c.compiles  # windows of 16 and 32 slots
    assert counters["stats"]["unique_graphs"] == lr_c.compiles, (dict(counters["stats"]), lr_c.compiles)
    _assert_close(lr_e.state, lr_c.state)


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
    import vmc_torch.learners.compiled as compiled
    from torch._dynamo.utils import counters

    trace = _trace("aot_eager")
    monkeypatch.setattr(compiled, "compile_function", trace)
    monkeypatch.setattr(linalg, "UNROLL_MIN_BATCH", 10**9)  # the eager forms: the states compare to 1e-5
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


@pytest.mark.parametrize("name,ahead", [("ksom", False), ("sc_paper", True), ("sc", False), ("sc", True)])
def test_fit_calls_its_graphs_without_dynamo_bit_for_bit(plant64, name, ahead, monkeypatch):
    """Inside fit a shape key's later calls replay its graph without dynamo (DirectCalls): over
    203 steps (log points every 50, whose callback makes each key go through dynamo again; sc with
    and without the look-ahead's pack sizes) the state and every logged mean are those of the fit
    that calls dynamo every time, bit for bit, and most steps were replayed."""
    import vmc_torch.learners.compiled as compiled
    import vmc_torch.learners.sc_paper as sc_paper

    monkeypatch.setattr(compiled, "compile_function", _trace("aot_eager"))
    monkeypatch.setattr(sc_paper, "LOOKAHEAD_MIN_SEEDS", 2 if ahead else 8)
    torch._dynamo.reset()
    runs = {}
    for direct in (False, True):
        monkeypatch.setattr(compiled, "DIRECT_CALLS", direct)
        lr, up, U, TH, st = _setup(plant64, name, n=203)
        logged = []
        lr.fit(U, TH, up, streams=st, compile=True, log_every=50,
               on_log=lambda t, means: logged.append({m: v.clone() for m, v in means.items()}))
        assert lr.compiled and lr.looks_ahead() == ahead
        runs[direct] = lr, logged
    (lr0, log0), (lr1, log1) = runs[False], runs[True]
    assert lr0.direct_calls == 0 and lr1.direct_calls >= 150, lr1.direct_calls
    assert lr0.state.keys() == lr1.state.keys()
    for k in lr0.state:
        assert torch.equal(lr0.state[k], lr1.state[k]), k
    assert len(log0) == len(log1) == 5
    for a, b in zip(log0, log1):
        assert all(torch.equal(a[m], b[m]) for m in a), a


def test_a_second_fit_reuses_the_first_fits_graphs(plant64, monkeypatch):
    """Each fit makes a StepRunner of its own; the capturing backend is one object per backend and
    options, so dynamo's cache (a graph per backend object) serves the next fit of the process:
    it traces nothing again, and its steps are replayed from its second call on."""
    import vmc_torch.learners.compiled as compiled
    from torch._dynamo.utils import counters

    monkeypatch.setattr(compiled, "compile_function", _trace("aot_eager"))
    torch._dynamo.reset()
    lr, up, U, TH, st = _setup(plant64, "ksom", n=60)
    counters.clear()
    lr.fit(U[:, :30], TH[:, :30], up, compile=True)
    graphs = counters["stats"]["unique_graphs"]
    lr.fit(U[:, 30:], TH[:, 30:], up, compile=True, t_offset=30)
    assert graphs >= 1 and counters["stats"]["unique_graphs"] == graphs
    assert lr.direct_calls == 29 and GraphCapture.around("aot_eager") is GraphCapture.around("aot_eager")


def test_a_step_that_changes_more_than_the_state_runs_through_dynamo(monkeypatch):
    """DirectCalls refuses a step whose effects the graph does not show (here a list it appends
    to, and a step returning a Python number): those keys run through dynamo every call, as with
    direct=False (a list dynamo rebuilds as it was traced: the skipped guards' contract, which a
    step that changes more than the state breaks)."""
    import vmc_torch.learners.compiled as compiled

    monkeypatch.setattr(compiled, "compile_function", _trace("eager"))

    class Counter:
        def __init__(self):
            self.state = {"x": torch.zeros(3)}
            self.calls = []

        def step(self, t, bump):
            self.state["x"] = self.state["x"] + t
            if bump:
                self.calls.append(bump)  # a side effect dynamo replays
            return {"x": self.state["x"] * 2}

        def returns_a_number(self, t, bump):
            self.state["x"].add_(t)
            return {"x": self.state["x"] * 2, "n": 3}

    for method in ("step", "returns_a_number"):
        seen = {}
        for direct in (True, False):
            torch._dynamo.reset()
            c = Counter()
            runner = StepRunner(getattr(c, method), lambda: 0, compile=True, device="cpu", direct=direct)
            with runner.loop():
                outs = [runner(torch.tensor(1.0), 1) for _ in range(4)]
            assert runner.direct_calls == 0
            assert outs[-1]["x"].tolist() == [8.0] * 3 and c.state["x"].tolist() == [4.0] * 3
            seen[direct] = list(c.calls)
        assert seen[True] == seen[False] == ([1] if method == "step" else []), seen
    # a step that changes only its state is replayed
    torch._dynamo.reset()
    c = Counter()
    runner = StepRunner(lambda t: c.step(t, 0), lambda: 0, compile=True, device="cpu")
    assert runner.direct is None  # not bound to a learner: through dynamo
    runner = StepRunner(c.step, lambda: 0, compile=True, device="cpu")
    with runner.loop():
        outs = [runner(torch.tensor(1.0), 0) for _ in range(4)]
    assert runner.direct_calls == 3 and outs[-1]["x"].tolist() == [8.0] * 3 and c.state["x"].tolist() == [4.0] * 3


def test_steps_per_call_must_be_a_positive_integer():
    from vmc_torch.errors import ConfigError
    from vmc_torch.learners.compiled import STEPS_PER_CALL, check_steps_per_call

    assert check_steps_per_call(0) == STEPS_PER_CALL == 1 and check_steps_per_call(3) == 3
    for bad in (-1, 2.5, True, "4"):
        with pytest.raises(ConfigError, match="steps_per_call must be an integer >= 1"):
            check_steps_per_call(bad)


def test_step_runner_checks_every_guard_under_a_new_key(monkeypatch):
    """Inside loop() a call under a key already run checks only the guards that tell the graphs
    apart; a call under a new key checks them all. A step whose graph bakes in a Python value
    that the key follows: dynamo's differentiating guards (the tensors' shapes) alone would run
    the first graph for the second value (x 2 again instead of x 3)."""
    import vmc_torch.learners.compiled as compiled

    trace = _trace("eager")
    monkeypatch.setattr(compiled, "compile_function", trace)
    torch._dynamo.reset()
    cfg = {"scale": 2.0}

    def step(x):
        return x * cfg["scale"]

    x = torch.ones(3)
    for skip in (True, False):
        torch._dynamo.reset()
        cfg["scale"] = 2.0
        runner = StepRunner(step, lambda: cfg["scale"], compile=True, device="cpu", skip_guards=skip)
        with runner.loop():
            assert runner(x).tolist() == [2.0] * 3 and runner(x).tolist() == [2.0] * 3
            cfg["scale"] = 3.0
            assert runner(x).tolist() == [3.0] * 3 and runner(x).tolist() == [3.0] * 3
            cfg["scale"] = 2.0  # both graphs cached: each key runs its own
            assert runner(x).tolist() == [2.0] * 3
        assert runner.compiles == 2
    # what loop() skips, shown: the stance alone, the second value not guarded, runs the first graph
    torch._dynamo.reset()
    fn = torch.compile(step, fullgraph=True, dynamic=False, backend="eager")
    cfg["scale"] = 2.0
    fn(x)
    cfg["scale"] = 3.0
    with torch.compiler.set_stance("default", skip_guard_eval_unsafe=True):
        assert fn(x).tolist() == [2.0] * 3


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


def test_sharded_fallback_books_no_compile_seconds(monkeypatch):
    """compile=true where the platform has no compiler, seeds in two forked shards (they inherit
    the patched check): each shard runs the eager step and books no compile seconds, its
    in-process set-up included, as StepRunner's fallback books none."""
    import vmc_torch.learners.compiled as compiled
    from vmc_torch import pipeline

    monkeypatch.setattr(compiled, "compile_support", lambda device: "no C++ compiler (test)")
    out = pipeline.train(Plant.default(), {"name": "ksom", "lattice": [3, 3, 3]}, [0, 1, 2, 3], 100, workers=2,
                         compile="true")
    assert out.learner.n_seeds == 4 and not out.compiled
    assert out.compile_seconds == 0.0


def test_compile_auto_compiles_long_runs_only(monkeypatch):
    """compile=auto: on for runs of AUTO_MIN_STEPS steps where a compiler exists, else off;
    true/false as given; anything else one line naming the value."""
    import vmc_torch.learners.compiled as compiled
    from vmc_torch.errors import ConfigError

    monkeypatch.setattr(compiled, "compile_support", lambda device: None)
    n = compiled.AUTO_MIN_STEPS
    assert compiled.resolve_compile("auto", "cpu", n) and not compiled.resolve_compile("auto", "cpu", n - 1)
    assert compiled.resolve_compile(True, "cpu", 1) and not compiled.resolve_compile("False", "cpu", 10 * n)
    monkeypatch.setattr(compiled, "compile_support", lambda device: "no C++ compiler (test)")
    assert not compiled.resolve_compile("auto", "cpu", 10 * n)
    with pytest.raises(ConfigError, match=r"^compile must be one of true \| false \| auto, got 'maybe'$"):
        compiled.resolve_compile("maybe", "cpu", n)
    # an evaluation's compile: auto is off (a cold compile of the reach costs more than it saves)
    from vmc_torch.config import eval_compile

    assert [eval_compile(v, "compile") for v in ("true", True, "false", False, "auto")] == [True, True, False, False, False]
    with pytest.raises(ConfigError, match=r"^eval.compile must be one of true \| false \| auto, got 'maybe'$"):
        eval_compile("maybe", "eval.compile")


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
def test_sharded_compiled_run_after_the_parent_compiled(tmp_path):
    """Forked shard workers compile in process: inductor's pool of compile subprocesses, inherited
    from a parent that has compiled already, used to hang them (a fresh process, with a timeout)."""
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(
        "from vmc_torch import pipeline\nfrom vmc_torch.plant import Plant\np = Plant.default()\n"
        "pipeline.train(p, {'name': 'ksom', 'lattice': [3, 3, 3]}, [0], 200, compile='true')\n"
        "out = pipeline.train(p, {'name': 'ksom', 'lattice': [3, 3, 3]}, [0, 1, 2, 3], 200, workers=2, compile='true')\n"
        "print('compiled', out.compiled, out.learner.n_seeds)\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "compiled True 4"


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


def test_step_store_default_follows_its_environment_variable(monkeypatch, tmp_path):
    """VMC_TORCH_PRECOMPILE: 0 / off turns the store off, a path is its directory, unset or 1 is
    inductor's cache directory; never on a device it was not measured on."""
    from vmc_torch.learners.compiled import PRECOMPILE_ENV, StepStore

    for off in ("0", "off", "false"):
        monkeypatch.setenv(PRECOMPILE_ENV, off)
        assert StepStore.default("cpu") is None
    monkeypatch.setenv(PRECOMPILE_ENV, str(tmp_path))
    assert StepStore.default("cpu").directory == str(tmp_path)
    assert StepStore.default("cuda") is None
    monkeypatch.delenv(PRECOMPILE_ENV)
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    assert StepStore.default("cpu").directory == os.path.join(cache_dir(), "vmc_torch_steps")


def test_step_store_names_a_folder_by_what_the_graph_depends_on(plant64, tmp_path):
    """One folder per learner, sizes, shape key, input shapes and compiler options; none for a step
    whose arguments' code is not this package's (its modules' sources are not checked)."""
    from vmc_torch.learners.compiled import StepStore

    store = StepStore(str(tmp_path))
    lr, up, U, TH, st = _setup(plant64, "ksom", S=2, n=60)
    lr.prepare_chunk(0, 60)
    args, opts = (torch.tensor(0.0, dtype=lr.dtype), U[:, 0], TH[:, 0], up), {"realize_opcount_threshold": 4}
    path = store.path(lr.step, lr.shape_key(), args, {}, opts)
    assert path == store.path(lr.step, lr.shape_key(), args, {}, opts) and path.startswith(str(tmp_path))
    lr3, up3, U3, TH3, _ = _setup(plant64, "ksom", S=3, n=60)
    lr3.prepare_chunk(0, 60)
    others = {store.path(lr3.step, lr3.shape_key(), (args[0], U3[:, 0], TH3[:, 0], up3), {}, opts),  # 3 seeds
              store.path(lr.step, lr.shape_key(), args, {}, {"realize_opcount_threshold": 8}),  # compiler options
              store.path(lr.step, lr.shape_key(), args[:1] + (U[:, 0].double().clone(), TH[:, 0], up), {}, opts)}
    assert path not in others and len(others) == 3

    class Foreign:  # a plant of the user's own code
        pass

    assert store.path(lr.step, lr.shape_key(), args[:3] + (Foreign(),), {}, opts) is None


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
def test_a_precompiled_step_loads_and_trains_bit_for_bit(plant64, tmp_path):
    """StepStore: a first run aot-compiles each shape key's step and saves it; a second run (a fresh
    runner and learner) loads every key instead of tracing it (dynamo makes no graph), replays it
    without dynamo after its first call, and trains to the ordinary compiled step's state bit for
    bit. A file whose saved guards fail (here: saved for 2 seeds, called with 3) is compiled again."""
    from torch._dynamo.utils import counters

    from vmc_torch.learners.compiled import KEEP_VERSIONS, StepStore

    def run(S, store):
        lr, up, U, TH, st = _setup(plant64, "ksom", S=S, n=60)
        runner = StepRunner(lr.step, lr.shape_key, compile=True, device="cpu", precompile=store)
        with runner.loop():
            state = _train(lr, up, U, TH, st, runner)
        return state, runner

    torch._dynamo.reset()
    ref, plain = run(2, False)
    assert plain.store is None and plain.compiles >= 1
    first = StepStore(str(tmp_path))
    a, r1 = run(2, first)
    assert (first.saves, first.loads) == (r1.compiles, 0)
    torch._dynamo.reset()
    counters.clear()
    for record in tmp_path.glob("*/*.json"):
        os.utime(record, (0, 0))
    second = StepStore(str(tmp_path))
    b, r2 = run(2, second)
    assert (second.loads, second.saves) == (r2.compiles, 0) and counters["stats"]["unique_graphs"] == 0
    assert all(r.stat().st_mtime > 0 for r in tmp_path.glob("*/*.json")), "a load marks its artifact used"
    assert r2.direct_calls == 60 - r2.compiles
    for k in ref:
        assert torch.equal(ref[k], a[k]) and torch.equal(ref[k], b[k]), k
    # each artifact names the modules it traced with their sources' hashes: an edit of one (here a
    # hash changed on disk) is a miss, compiled and saved again
    import json

    records = sorted(tmp_path.glob("*/*.json"))
    sources = json.loads(records[0].read_text())
    assert "vmc_torch.learners.ksom" in sources
    records[0].write_text(json.dumps({**sources, "vmc_torch.learners.ksom": "0" * 64}))
    stale = [records[0].parent / f"{'0' * 31}{i}" for i in range(KEEP_VERSIONS)]  # older versions' artifacts
    for i, name in enumerate(stale):
        name.with_suffix(".json").write_text(json.dumps({"vmc_torch.learners.ksom": "1" * 64}))
        name.with_suffix(".bin").write_bytes(b"")
        os.utime(name.with_suffix(".json"), (i + 1, i + 1))
    edited = StepStore(str(tmp_path))
    run(2, edited)
    assert edited.saves == 1 and edited.loads == r2.compiles - 1
    # saved over the edited record (same sources, same name): it and the 3 newest stale ones are kept
    kept = sorted(p.stem for p in records[0].parent.glob("*.json"))
    assert kept == sorted([records[0].stem] + [x.name for x in stale[1:]]), kept
    assert not stale[0].with_suffix(".bin").exists()
    # a record that does not parse (being written, say) hides none of the others
    (records[0].parent / ("0" * 30 + ".json")).write_text("{")
    assert edited.load(str(records[0].parent)) is not None

    # every file under one name: the 2-seed step loads, its guards (the state's shapes) fail for 3
    names = sorted(tmp_path.iterdir())
    shared = StepStore(str(tmp_path))
    shared.path = lambda *args: str(names[0])
    c, r3 = run(3, shared)
    assert shared.saves >= 1 and shared.loads + shared.saves == r3.compiles
    ref3, _ = run(3, False)
    assert all(torch.equal(ref3[k], c[k]) for k in ref3)
    assert shared.load(str(names[0])) is not None  # saved over with a 3-seed step


@pytest.mark.skipif(compile_support("cpu") is not None, reason=f"inductor cannot compile here: {compile_support('cpu')}")
def test_fit_loads_its_steps_from_the_store_with_a_noise_stream(plant64, tmp_path, monkeypatch):
    """fit(compile=True) through the default store (VMC_TORCH_PRECOMPILE=<dir>): the training plant
    carries a noise stream (as pipeline.train's does), which fit leaves out of the compiled step's
    arguments (a torch.Generator makes saved guards unloadable), so a second fit loads every key
    (dynamo makes no graph) and trains to the same state bit for bit."""
    from torch._dynamo.utils import counters

    from vmc_torch.learners.compiled import PRECOMPILE_ENV

    monkeypatch.setenv(PRECOMPILE_ENV, str(tmp_path))
    states = []
    for run in range(2):
        torch._dynamo.reset()
        counters.clear()
        lr, up, U, TH, st = _setup(plant64, "ksom", S=2, n=60)
        noisy = UnitPlant(up.plant, limiter=up.limiter, generator=torch.Generator().manual_seed(3))
        lr.fit(U, TH, noisy, streams=st, compile=True)
        assert lr.compiled and lr.compiles >= 1
        states.append(lr.state)
        graphs = counters["stats"]["unique_graphs"]
    assert graphs == 0, "the second fit traced its step again"
    assert len(list(tmp_path.glob("*/*.bin"))) == lr.compiles and not list(tmp_path.glob("*/unloadable"))
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
