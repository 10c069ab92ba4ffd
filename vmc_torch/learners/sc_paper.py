"""The redundancy-preserving SOM with sub-clustering in joint space (paper §4.2-4.5).

Each neuron gamma holds w_gamma [4] and a variable number N_gamma of joint sub-clusters
(theta_gamma^j [6], A_gamma^j [6, 4]) in padded banks: theta [S, L, C, 6], A [S, L, C, 6, 4],
count [S, L] (slot j is live where j < count). Cases I / II(b) / II(c) of step (4) are masks.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from typing import Dict, List, Optional

import torch

from ..criteria import Candidates, Criterion, choose, condition_number
from ..errors import ConfigError
from ..linalg import mat_vec
from .base import Learner, SOMOptions, UnitPlant, broyden_update, per_seed, uniform

A_INIT = ("nearest", "random")
# where a step sizes the next one by its winners' banks (a host read between steps: free on a
# CPU, a device sync elsewhere, which keeps the chunk's window), and from how many seeds a
# process: each size at each bank capacity is a graph to compile (one seed looking ahead, cold
# cache: 125 -> 190 s) and it pays by the seeds' slots (10 seeds late in training: ~256 rows,
# each winner's count + 1, instead of 10 x 48 for the fullest bank's window; a step -17 %)
LOOKAHEAD_DEVICES = ("cpu",)
LOOKAHEAD_MIN_SEEDS = 8


def _round_up(n: int, step: int) -> int:
    """The least multiple of step that is >= n."""
    return -(-n // step) * step


@dataclass
class SlotPack:
    """The winners' slots a training step works on, one row each (steps 4-7 are per slot).

    seed [P], slot [P]: the row's seed and slot of its winner's bank; offset [S]: the row of each
    seed's slot 0 (a seed's rows are consecutive).  Each seed has `width` rows: its whole window,
    or (packed) only its winner's count + 1 slots (the live ones and the one Case I / II(c) may
    fill).  Rows past the last seed's pad the batch to a fixed P: they hold a slot no step touches
    (the seed with the fewest sub-clusters, its count + 1), so they read and write it unchanged."""

    seed: torch.Tensor
    slot: torch.Tensor
    offset: torch.Tensor
    window: Optional[int] = None  # every seed's whole window of this many slots (rows = S x window)

    @classmethod
    def whole(cls, n_seeds: int, window: int, device) -> "SlotPack":
        """Every seed's first `window` slots, seed-major (no pad)."""
        r = torch.arange(n_seeds * window, device=device)
        return cls(r // window, r % window, torch.arange(n_seeds, device=device) * window, window)

    def index(self, mu: torch.Tensor):
        """Where the rows are in a bank [S, L, C, ...] for the winners mu [S]: a row per (seed,
        mu, slot); whole windows: the window's slice of each winner's bank (its rows' order)."""
        if self.window is not None:
            seeds = torch.arange(self.offset.shape[0], device=mu.device)
            return (seeds.unsqueeze(-1), mu.unsqueeze(-1), torch.arange(self.window, device=mu.device))
        return (self.seed, self.spread(mu), self.slot)

    def take(self, bank: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """The rows of bank [S, L, C, ...] -> [P, ...] (whole windows: a slice per winner)."""
        if self.window is not None:
            S = self.offset.shape[0]
            return bank[torch.arange(S, device=mu.device), mu, :self.window].flatten(0, 1)
        return bank[self.index(mu)]

    def put(self, bank: torch.Tensor, mu: torch.Tensor, rows: torch.Tensor) -> None:
        """Write rows [P, ...] back into bank [S, L, C, ...] in place (a pad row writes what it read)."""
        if self.window is not None:
            rows = rows.unflatten(0, (self.offset.shape[0], self.window))
        bank.index_put_(self.index(mu), rows)

    @classmethod
    def build(cls, width: torch.Tensor, count: torch.Tensor, rows: int) -> "SlotPack":
        """width [S] rows per seed (sum <= rows), count [S] the winners' counts -> the pack of `rows` rows."""
        # the running sum as a masked sum: cumsum is an extern call on a CPU (~1 % of a compiled
        # 10-seed sc step), this a fused loop (integers: the same numbers)
        i = torch.arange(width.shape[0], device=width.device)
        end = (width * (i <= i.unsqueeze(-1))).sum(-1)  # [S]: end[s] = sum_{j <= s} width[j]
        offset = end - width
        r = torch.arange(rows, device=width.device)
        seed = (r.unsqueeze(-1) >= end).sum(-1)  # [P]: the seed whose rows hold r; S past the last
        pad = seed >= width.shape[0]
        # the seed with the fewest: its slot count + 1 is empty (< width wherever a pad is needed)
        seed = torch.where(pad, count.argmin(), seed)
        slot = torch.where(pad, count.min() + 1, r - offset[seed])
        return cls(seed, slot, offset)

    def spread(self, x: torch.Tensor) -> torch.Tensor:
        """Per seed [S, ...] -> per row [P, ...] (whole windows: a broadcast, no gather)."""
        if self.window is not None:
            return x.unsqueeze(1).expand(x.shape[0], self.window, *x.shape[1:]).flatten(0, 1)
        return x[self.seed]

    def row(self, j: torch.Tensor) -> torch.Tensor:
        """Slot j [S] of each seed -> its row [S]."""
        return self.offset + j

    def seed_sum(self, x: torch.Tensor) -> torch.Tensor:
        """Per row [P] -> summed per seed [S] (a pad row must carry 0)."""
        if self.window is not None:
            return x.unflatten(0, (-1, self.window)).sum(1)
        return torch.zeros(self.offset.shape[0], device=x.device, dtype=x.dtype).index_add(0, self.seed, x)


@dataclass
class SubclusterOptions(SOMOptions):
    """§4.2's options (`model=sc_paper`); Table III: (eta_w, eta_t, eta_a, sigma) = (0.1, 0.5, 0.9, 1.5)."""

    K: float = 1.0  # Eq. (21): creation threshold in normalised joint space (§5.2)
    sigma_sub: float = 0.1  # sigma_t of the index neighbourhood h_beta_j, Eq. (22)
    capacity: int = 48  # initial bank size C (grown when needed, never dropped)
    a_init: str = "nearest"  # a new sub-cluster's A (the paper is silent): nearest | random

    def check(self) -> None:
        super().check()
        if not self.K > 0:
            raise ConfigError(f"model.K must be > 0 (normalised joint distance), got {self.K}")
        if not self.sigma_sub > 0:
            raise ConfigError(f"model.sigma_sub must be > 0, got {self.sigma_sub}")
        if self.capacity < 1:
            raise ConfigError(f"model.capacity must be >= 1, got {self.capacity}")
        if self.a_init not in A_INIT:
            raise ConfigError(f"model.a_init {self.a_init!r} not supported. Available: {', '.join(A_INIT)}")


class SubclusterSOM(Learner):
    """§4.2 as written (`model=sc_paper`).

    K: creation threshold in normalised joint space (§5.2: 1.0); sigma_sub: spread sigma_t of the
    index neighbourhood h_beta_j of Eq. (22); capacity: initial bank size C (grown, never dropped);
    a_init: how a new sub-cluster's A starts (the paper is silent): "nearest" copies A of the
    neuron's nearest sub-cluster beta of Eq. (21), its first one takes the neuron's random initial
    A; "random" always takes the neuron's random initial A.
    """

    name = "sc_paper"
    Options = SubclusterOptions
    MIN_HEADROOM = 8  # grow the banks when fewer free slots than this are left

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.capacity = int(self.options.capacity)  # grows with the banks
        self.slots = self.capacity  # the slot window of a training step's winners (prepare_chunk)
        self.ahead: Optional[int] = None  # the rows the last step found the next one needs (next_window)
        self.step_rows: Optional[int] = None  # the rows this step packs its winners' slots in (before_step)
        self._cond: Optional[torch.Tensor] = None  # cache of cond(A) [S, L, C] for criterion mc
        self._shared: Optional[tuple] = None  # shared_query: (u, theta_current, {block start: candidates})

    def state_shapes(self):
        S, L, n = self.n_seeds, self.lattice.size, self.n_joints
        return {"w": (S, L, 4), "theta": (S, L, None, n), "A": (S, L, None, n, 4), "count": (S, L),
                "A0": (S, L, n, 4)}

    def load_state_dict(self, state, copy: bool = True) -> None:
        super().load_state_dict(state, copy)
        self.capacity = self.slots = self.state["theta"].shape[2]
        self.end_lookahead()
        self._cond = None

    def init_state(self, generators: List[torch.Generator]) -> None:
        """w ~ U(-1, 1); empty banks; each neuron's initial A ~ U(-a, a) (one generator per seed)."""
        S, L, n, C, a = self.n_seeds, self.lattice.size, self.n_joints, self.capacity, self.a_init_scale
        dev, dt = self.device, self.dtype
        self.state = {
            "w": per_seed(lambda g: uniform((L, 4), g, -1, 1, dev, dt), generators),
            "A0": per_seed(lambda g: uniform((L, n, 4), g, -a, a, dev, dt), generators),
            "theta": torch.zeros(S, L, C, n, device=dev, dtype=dt),
            "A": torch.zeros(S, L, C, n, 4, device=dev, dtype=dt),
            "count": torch.zeros(S, L, device=dev, dtype=torch.long),
        }
        self._cond = None

    # ------------------------------------------------------------------ capacity
    SLOT_STEP = 16  # the slot window is a multiple of this (fewer distinct shapes: fewer recompiles)
    PACK_STEP = 64  # a packed step's rows are a multiple of this per PACK_SEEDS seeds (ditto)
    # ... so a run sweeps about as many pack sizes (graphs to compile) whatever its seeds: the
    # rows grow from ~S to ~25 S over training (50 seeds a process: 5 sizes of 320 rows, not 21 of 64)
    PACK_SEEDS = 10

    def prepare_chunk(self, t: int, remaining: int) -> int:
        """A step adds at most one sub-cluster per seed, so `C - max(count)` steps are safe; grow
        the banks (x1.5) when fewer than min_headroom are left.  The steps of the chunk read and
        write only the first `slots` slots of the winner's bank: max(count) + MIN_HEADROOM rounded
        up to SLOT_STEP (at most C); every slot past it is empty for every neuron until the chunk
        ends, and a step leaves an empty slot as it is, so the result is the full-capacity step's.
        One host sync per check. Where the learner looks ahead, each step then packs only its
        winners' slots that can be live (next_window)."""
        most = int(self.state["count"].max())
        if self.capacity - most < self.MIN_HEADROOM:
            self.grow(max(self.capacity * 3 // 2, most + 2 * self.MIN_HEADROOM))
        self.slots = min(self.capacity, _round_up(most + self.MIN_HEADROOM, self.SLOT_STEP))
        return min(remaining, self.slots - most)

    def looks_ahead(self) -> bool:
        return self.device.type in LOOKAHEAD_DEVICES and self.n_seeds >= LOOKAHEAD_MIN_SEEDS

    def next_window(self, needs: torch.Tensor) -> None:
        """The next step's rows: its winners' counts + 1 (room for Case I / II(c)) summed over the
        seeds, rounded up to `pack_step`, at most every seed's window (a pack changes no result).
        Late in training the winners hold ~23 sub-clusters while the largest bank holds ~50:
        10 seeds ~256 rows instead of 10 x 48."""
        whole = self.n_seeds * self.slots
        need = int(needs)  # the one host read between steps
        rows = _round_up(max(need, 1), self.pack_step())
        self.ahead = rows if rows < whole else None

    def pack_step(self) -> int:
        """The multiple a packed step's rows are rounded up to: PACK_STEP per PACK_SEEDS seeds."""
        return self.PACK_STEP * -(-self.n_seeds // self.PACK_SEEDS)

    def before_step(self) -> None:
        # the step reads this one attribute, however its rows were chosen: one graph per pack
        self.step_rows = self.ahead
        self.ahead = None

    def end_lookahead(self) -> None:
        self.ahead = self.step_rows = None

    def state_changed(self) -> None:
        self._cond = None

    def shape_key(self):
        return (super().shape_key(), self.slots if self.step_rows is None else None, self.step_rows)

    def slot_pack(self, count: torch.Tensor) -> SlotPack:
        """The rows of this step (count [S]: its winners' counts): packed where before_step chose a
        size, else every seed's whole window (S x slots rows, no pad)."""
        if self.step_rows is None:
            return SlotPack.whole(self.n_seeds, self.slots, self.device)
        return SlotPack.build(count + 1, count, self.step_rows)

    def compact(self) -> None:
        """Drop the bank slots no neuron uses (capacity -> the largest sub-cluster count): solving
        then works on [S, T, C] candidates with C the live maximum, not the training headroom
        (identical answers: empty slots never compete).  One host sync; training may grow again."""
        keep = max(1, int(self.state["count"].max()))
        if keep >= self.capacity:
            return
        for key in self.BANK:
            self.state[key] = self.state[key][:, :, :keep].contiguous()
        self.capacity = self.slots = keep
        self.end_lookahead()
        self._cond = None

    def grow(self, capacity: int) -> None:
        """Pad the banks to `capacity` slots (live sub-clusters are kept as they are)."""
        extra = capacity - self.capacity
        if extra <= 0:
            return
        for key in self.BANK:
            bank = self.state[key]
            pad = torch.zeros(*bank.shape[:2], extra, *bank.shape[3:], device=bank.device, dtype=bank.dtype)
            self.state[key] = torch.cat([bank, pad], dim=2)
        self.capacity = capacity
        self._cond = None

    # ------------------------------------------------------------------ training, §4.2 steps 3-7
    # per-sub-cluster tensors [S, L, C, ...]: gathered for the winner, updated, written back
    BANK = ("theta", "A")

    def step(self, t, u_t, theta_t, plant: UnitPlant, u_next: Optional[torch.Tensor] = None,
             **streams) -> Dict[str, torch.Tensor]:
        """One sample (u_t [S, 4], theta_t [S, 6], unit) per seed; u_next [S, 4]: the next sample
        (looks_ahead), whose winners' needs the step returns as "next_needs"."""
        lr = self.schedules.values(t)
        # Eq. (21)'s window: the chunk's (every slot past it is empty, prepare_chunk); packed, the
        # whole bank (a few distances more, and one graph per pack size, not per pack and window)
        W = self.slots if self.step_rows is None else self.capacity
        # step 3: clustering in the input space, Eqs. (6) and (13)
        mu = self.winner(u_t.unsqueeze(1))[:, 0]  # [S]
        self.update_weights(u_t, self.lattice.neighbourhood(mu, lr["sigma"]), lr["eta_w"])
        # step 4: clustering in the output space; Eq. (21) over the winner's window [S, W]
        N = self.gather_neuron("count", mu)  # [S]
        th_w = self.state["theta"][self.seeds, mu, :W]  # [S, W, 6]
        live_w = torch.arange(W, device=self.device) < N.unsqueeze(-1)
        d = (th_w - theta_t.unsqueeze(1)).norm(dim=-1).masked_fill(~live_w, float("inf"))
        d_min, beta = d.min(dim=-1)  # Eq. (21)
        create = d_min >= self.K  # Case I (N = 0: d_min = inf) and Case II(c); d_min = K creates
        # the rest is per slot, on the rows of the winners' slots (before_step: packed or whole windows)
        pack = self.slot_pack(N)
        bank = {k: pack.take(self.state[k], mu) for k in self.BANK}  # theta [P, 6], A [P, 6, 4], ...
        n, slot = pack.spread(N), pack.slot
        live = slot < n
        # Case II(b), Eq. (22): h_beta_j = exp(-(beta - j)^2 / (2 sigma_t^2)) over live slots
        h_sub = torch.exp(-(pack.spread(beta) - slot).to(self.dtype).square() / (2 * self.sigma_sub ** 2))
        h_sub = h_sub * (live & ~pack.spread(create))
        th = bank["theta"]
        bank["theta"] = torch.lerp(th, pack.spread(theta_t), lr["eta_t"] * h_sub.unsqueeze(-1))
        # Case I / II(c): theta_t becomes centre N_mu + 1
        new = (slot == n) & pack.spread(create)  # [P]
        self.new_subclusters(bank, new, mu, beta, N, u_t, theta_t, pack)
        N = N + create.long()
        live = slot < pack.spread(N)
        extra_moves = self.after_clustering(bank, h_sub, live, plant, pack, beta)
        u = pack.spread(u_t)  # [P, 4]: each row's target
        # step 5: coarse movements of every sub-cluster, Eq. (23)
        theta0, _ = plant.command(bank["theta"] + self.coarse_offset(bank, mu, u, pack))
        v0, _ = plant.observe(theta0)
        # step 6: fine movements, Eq. (24)
        theta1, _ = plant.command(theta0 + self.fine_step(bank, v0, u) + self.fine_excitation(streams, pack))
        v1, x1 = plant.observe(theta1)
        # step 7: the Jacobians
        self.learn_jacobians(bank, live, u, theta0, v0, theta1, v1, lr)
        # write the rows back (a pad row writes its empty slot as it read it)
        # (advanced indices, no slice: a compiled step then writes these slots in place instead
        # of copying the whole bank through a slice_scatter)
        for k in self.BANK:
            pack.put(self.state[k], mu, bank[k])
        self.state["count"][self.seeds, mu] = N
        # the sub-cluster this sample fell into: beta, or the new one
        j = pack.row(torch.where(create, N - 1, beta))
        # robot moves this sample cost: a coarse and a fine move for every sub-cluster (+ extra)
        moves = 2 * N.to(self.dtype) + extra_moves
        out = {"v1": v1[j], "x1": x1[j], "robot_moves": moves}
        if u_next is not None:  # Eq. (6) for the next sample, on the weights and counts this step left
            out["next_needs"] = (self.gather_neuron("count", self.winner(u_next.unsqueeze(1))[:, 0]) + 1).sum()
        return out

    def new_subclusters(self, bank, new, mu, beta, N, u_t, theta_t, pack: SlotPack) -> None:
        """Fill the rows `new` [P] (Case I / II(c)): theta = theta_t, A as `a_init` says."""
        A0 = self.gather_neuron("A0", mu)  # [S, 6, 4]
        if self.a_init == "nearest":
            A0 = torch.where((N > 0).view(-1, 1, 1), self.state["A"][self.seeds, mu, beta], A0)
        bank["theta"] = torch.where(new.unsqueeze(-1), pack.spread(theta_t), bank["theta"])
        bank["A"] = torch.where(new.view(-1, 1, 1), pack.spread(A0), bank["A"])

    def after_clustering(self, bank, h_sub, live, plant: UnitPlant, pack: SlotPack, beta: torch.Tensor):
        """Hook after step 4 (sc re-observes the centres Eq. (22) moved; beta [S] Eq. (21)'s slot)
        -> robot moves it made [S]; §4.2: none."""
        return 0.0

    def coarse_anchor(self, bank, mu, pack: SlotPack) -> torch.Tensor:
        """Where Eq. (23) linearises: the winner's weight w_mu (after Eq. (13)), per row [P, 4]."""
        return pack.spread(self.gather_neuron("w", mu))

    def coarse_offset(self, bank, mu, u, pack: SlotPack) -> torch.Tensor:
        """The training coarse move of Eq. (23) from each centre: A (u - anchor), u [P, 4] -> [P, 6]."""
        return mat_vec(bank["A"], u - self.coarse_anchor(bank, mu, pack))

    def fine_step(self, bank, v0, u) -> torch.Tensor:
        """The training fine move Eq. (24) from the landings v0 [..., 4] to u [..., 4]: A (u - v0) [..., 6]."""
        return mat_vec(bank["A"], u - v0)

    def fine_excitation(self, streams, pack: SlotPack) -> torch.Tensor | float:
        """Added to the training fine move of Eq. (24), per row; §4.2: nothing."""
        return 0.0

    def learn_jacobians(self, bank, live, u_t, theta0, v0, theta1, v1, lr) -> None:
        """Eqs. (25)-(26) from the fine move of every live sub-cluster, guarded where ||dv||^2 is tiny."""
        bank["A"] = broyden_update(bank["A"], theta1 - theta0, v1 - v0, rate=lr["eta_a"] * live)

    # ------------------------------------------------------------------ solving, §4.3-4.5
    def cond(self) -> torch.Tensor:
        """cond(A_gamma^j) [S, L, C] (cached until the banks change)."""
        if self._cond is None:
            self._cond = condition_number(self.state["A"])
        return self._cond

    def winner_live(self, u: torch.Tensor) -> torch.Tensor:
        """Eq. (6) over neurons that hold at least one sub-cluster (others have no answer)."""
        w = self.state["w"]
        d2 = torch.baddbmm(w.square().sum(-1).unsqueeze(1), u, w.transpose(1, 2), alpha=-2)  # [S, T, L]
        dead = (self.state["count"] == 0).unsqueeze(1)
        return d2.masked_fill(dead, float("inf")).argmin(dim=-1)

    def winner_slots(self, u: torch.Tensor):
        """The winners of u [S, T, 4] and their banks: -> (mu [S, T], theta [S, T, C, 6],
        A [S, T, C, 6, 4], live mask [S, T, C], cond [S, T, C])."""
        mu = self.winner_live(u)
        th = self.gather_neuron("theta", mu)
        A = self.gather_neuron("A", mu)
        mask = torch.arange(self.capacity, device=self.device) < self.gather_neuron("count", mu).unsqueeze(-1)
        return mu, th, A, mask, self.cond()[self.seeds.view(-1, 1), mu]

    def coarse_outputs(self, u: torch.Tensor, mu: torch.Tensor, th: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """Eq. (23)/(27) for every slot of the winners mu [S, T]: theta^j + A^j (u - w_mu) [S, T, C, 6]."""
        return th + mat_vec(A, (u - self.gather_neuron("w", mu)).unsqueeze(-2))

    def candidates(self, u: torch.Tensor, theta_current: Optional[torch.Tensor] = None):
        """Every answer of the winner: u [S, T, 4] -> (Candidates with [S, T, C, ...], mu [S, T])."""
        mu, th, A, mask, cond = self.winner_slots(u)
        return Candidates(th, self.coarse_outputs(u, mu, th, A), A, mask, cond, theta_current), mu

    def trained_only(self, mask: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """The live sub-clusters of the winners mu [S, T] that may answer (mask [S, T, C]); §4.2: all."""
        return mask

    def limit_scaled(self, theta_centre: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """The coarse offset of Eq. (23) from theta_centre [..., 6] as commanded; §4.2: as it is."""
        return offset

    def query(self, u: torch.Tensor, criterion: Criterion = "la", theta_current: Optional[torch.Tensor] = None):
        """Eq. (27): the chosen sub-cluster beta's coarse output and its A (for Eq. (28))."""
        theta0, A, _ = self.ranked(u, criterion, theta_current, 1)
        return theta0[0], A[0]

    QUERY_BLOCK = 32  # targets a block in an eager query: 20 seeds x 32 x 50 slots = 7 MB of models

    def by_target_blocks(self, answer, u: torch.Tensor, theta_current: Optional[torch.Tensor], dim: int):
        """answer(candidates, mu) -> a tuple of tensors, from the candidates of u [S, T, 4] (and
        theta_current [S, T, 6] or None) eagerly in blocks of QUERY_BLOCK targets, each output
        concatenated along `dim` (its target axis).  A query's candidates are [S, T, C, ...]: for a
        whole chunk (8,192 seed-targets) each of its temporaries is freshly allocated and
        page-faulted (the models M alone ~135 MB); blocks reuse memory and stay in cache.  Every op
        is per target: the same answers, bit for bit.  Compiled, one block.  Inside shared_query
        of these u and theta_current, each block's candidates are computed once."""
        T = max(u.shape[1], 1)
        B = T if torch.compiler.is_compiling() else self.QUERY_BLOCK
        parts = [answer(*self._block_candidates(u, theta_current, a, B)) for a in range(0, T, B)]
        return parts[0] if len(parts) == 1 else tuple(torch.cat(x, dim) for x in zip(*parts))

    def _block_candidates(self, u, theta_current, a: int, B: int):
        """candidates of the targets a:a + B (memoised inside shared_query of exactly u, theta_current)."""
        shared = None if torch.compiler.is_compiling() else self._shared
        memo = shared[2] if shared is not None and shared[0] is u and shared[1] is theta_current else {}
        if a not in memo:
            memo[a] = self.candidates(u[:, a:a + B], None if theta_current is None else theta_current[:, a:a + B])
        return memo[a]

    @contextlib.contextmanager
    def shared_query(self, u: torch.Tensor, theta_current: Optional[torch.Tensor] = None):
        """Learner.shared_query: the candidates (Eq. 27's answers of the winner, the filters of
        §4.4) do not depend on the criterion, so the reaches of one chunk with each criterion
        compute them once, block by block; only the choice and what follows it are per criterion.
        Eager (a compiled query ignores it); the same answers, bit for bit."""
        self._shared = (u, theta_current, {})
        try:
            yield
        finally:
            self._shared = None

    def ranked(self, u: torch.Tensor, criterion: Criterion, theta_current: Optional[torch.Tensor], n: int):
        """The criterion's n best candidates of the winner, best first: theta0 [n, S, T, 6],
        A [n, S, T, 6, 4], valid [n, S, T] (False where the neuron has fewer live candidates)."""
        return self.by_target_blocks(lambda c, mu: self._ranked(c, criterion, n), u, theta_current, 2)

    def _ranked(self, c: Candidates, criterion: Criterion, n: int):
        slots = torch.arange(self.capacity, device=self.device)
        mask, out = c.mask, []
        for _ in range(n):
            beta = choose(replace(c, mask=mask), criterion)  # [S, T]
            out.append((self.pick(c.theta0, beta), self.pick(c.A, beta), mask.gather(-1, beta.unsqueeze(-1)).squeeze(-1)))
            mask = mask & (slots != beta.unsqueeze(-1))
        return tuple(torch.stack(x) for x in zip(*out))

    @staticmethod
    def pick(x: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        """x [S, T, C, ...] at the chosen slots beta [S, T] -> [S, T, ...]."""
        index = beta.view(*beta.shape, 1, *([1] * (x.dim() - 3))).expand(*beta.shape, 1, *x.shape[3:])
        return torch.gather(x, 2, index).squeeze(2)

    def query_neighbourhood(self, u: torch.Tensor, criterion: Criterion = "la",
                            theta_current: Optional[torch.Tensor] = None, sigma: float = 1.0, radius: int = 1):
        """Eqs. (32)-(33): average over the winner's lattice neighbours (within `radius` per axis)
        of each neighbour's chosen sub-cluster, keeping only those *similar* to the winner's
        choice (||theta_gamma^beta(gamma) - theta_mu^beta|| < K, §4.5); h_gamma = exp(-||gamma-mu||^2/sigma^2)."""
        mu = self.winner_live(u)  # [S, T]
        nbr, nbr_ok = self._neighbours(radius)  # [L, M], [L, M]
        gam = nbr[mu]  # [S, T, M]
        count = self.gather_neuron("count", gam)  # [S, T, M]
        ok = nbr_ok[mu] & (count > 0)
        S, T, M = gam.shape
        idx = self.seeds.view(-1, 1, 1)
        th = self.gather_neuron("theta", gam)  # [S, T, M, C, 6]
        mask = torch.arange(self.capacity, device=self.device) < count.unsqueeze(-1)
        tc = None if theta_current is None else theta_current.unsqueeze(2).expand(S, T, M, -1)
        c = Candidates(th, th, None, mask, self.cond()[idx, gam], tc)
        beta = choose(c, criterion)  # [S, T, M]
        th_b = torch.gather(th, 3, beta[..., None, None].expand(S, T, M, 1, th.shape[-1])).squeeze(3)
        A_b = self.state["A"][idx, gam, beta]  # [S, T, M, 6, 4]
        centre = (nbr[mu] == mu.unsqueeze(-1))  # the winner itself
        th_mu = (th_b * centre.unsqueeze(-1)).sum(2, keepdim=True)
        similar = ok & (((th_b - th_mu).norm(dim=-1) < self.K) | centre)
        d2 = self.lattice.dist2[mu.unsqueeze(-1), gam]  # [S, T, M]
        h = torch.exp(-d2 / sigma ** 2) * similar
        h = h / h.sum(-1, keepdim=True)
        w_g = self.gather_neuron("w", gam)  # [S, T, M, 4]
        theta0 = (h.unsqueeze(-1) * (th_b + mat_vec(A_b, u.unsqueeze(2) - w_g))).sum(2)  # Eq. (32)
        A_avg = (h[..., None, None] * A_b).sum(2)  # the fine-move map of Eq. (33)
        return theta0, A_avg

    def _neighbours(self, radius: int):
        """Lattice neighbours of every neuron within `radius` along each axis: index [L, M], valid [L, M]."""
        coords = self.lattice.coords.long()  # [L, 3]
        r = torch.arange(-radius, radius + 1, device=self.device)
        offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)  # [M, 3]
        nb = coords.unsqueeze(1) + offsets  # [L, M, 3]
        sides = torch.tensor(self.lattice.sides, device=self.device)
        valid = ((nb >= 0) & (nb < sides)).all(-1)
        nb = nb.clamp(min=torch.zeros_like(sides), max=sides - 1)
        index = (nb[..., 0] * sides[1] + nb[..., 1]) * sides[2] + nb[..., 2]
        return index, valid

    @torch.no_grad()
    def adapt(self, u: torch.Tensor, result, plant: UnitPlant, criterion: Criterion = "la",
              theta_current=None) -> None:
        """Online learning while solving (§5.3.2): Eq. (26) on the chosen sub-cluster of the winner
        from the first fine move of `result` (u [S, T, 4], T = 1 in trajectory tracking)."""
        if result.theta.shape[0] < 2:
            return
        c, mu = self.candidates(u, theta_current)
        beta = choose(c, criterion)  # [S, T]
        self.learn_move(mu, beta, result, self.schedules.pairs["eta_a"][1])  # the final rate of Eq. (16)

    def learn_move(self, mu: torch.Tensor, beta: torch.Tensor, result, rate: float) -> None:
        """Eq. (26) on the sub-clusters (mu, beta) [S, T] from the first fine move of `result`."""
        self.update_jacobian(mu, beta, result.theta[1] - result.theta[0], result.v[1] - result.v[0], rate)

    def update_jacobian(self, mu: torch.Tensor, beta: torch.Tensor, dtheta: torch.Tensor, dv: torch.Tensor,
                        rate: float) -> None:
        """Eq. (26) on the sub-clusters (mu, beta) [S, ...] from one move each (dtheta [S, ..., 6],
        dv [S, ..., 4]); the cached cond(A) follows."""
        idx = self.seeds.view(-1, *([1] * (mu.dim() - 1)))
        self.set_jacobian(mu, beta, broyden_update(self.state["A"][idx, mu, beta], dtheta, dv, rate=rate))

    def set_jacobian(self, mu: torch.Tensor, beta: torch.Tensor, A: torch.Tensor) -> None:
        """A of the sub-clusters (mu, beta) [S, ...] <- A [S, ..., 6, 4]; the cached cond(A) follows."""
        idx = self.seeds.view(-1, *([1] * (mu.dim() - 1)))
        self.state["A"][idx, mu, beta] = A
        if self._cond is not None:
            self._cond[idx, mu, beta] = condition_number(A)

    def subcluster_counts(self) -> torch.Tensor:
        """count [S, L]: N_gamma of every neuron."""
        return self.state["count"]

