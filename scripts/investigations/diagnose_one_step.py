"""Where the one-fine-step error of sc comes from (issue 13): per reach, the coarse move's
linearisation distance ||u - v^j||, the coarse error, the Jacobian's quality at the landing point
(the image residual (I - J A) e0 of the fine step, J measured on the plant for diagnosis only),
an oracle fine step with A = pinv(J) from the same landing, the limits.  Binned by quantile of the
one-step error.  usage: PYTHONPATH=. python scripts/investigations/diagnose_one_step.py CHECKPOINT [n_test] [k=v ...]"""
import sys

import torch

from vmc_torch import pipeline
from vmc_torch.criteria import choose
from vmc_torch.learners import UnitPlant
from vmc_torch.learners.reach import position_pinv, probe_jacobian
from vmc_torch.tasks import isolated_targets


def parse(v):
    for f in (int, float):
        try:
            return f(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v, v)


def main():
    path = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 5000
    reach = dict(a.split("=", 1) for a in sys.argv[3:])
    reach = {k: parse(v) for k, v in reach.items()}
    torch.set_grad_enabled(False)
    loaded = pipeline.load(path, "cpu", torch.float32, reach)
    L, plant = loaded.learner, loaded.plant
    g = torch.Generator().manual_seed(12345)
    tg = isolated_targets(plant, n, g)
    up = UnitPlant(plant, limiter=L.limiter)
    norm = up.norm
    S = L.n_seeds
    u = norm.u_to_unit(tg["u"]).expand(S, -1, -1).contiguous()
    tc = norm.theta_to_unit(tg["theta_current"]).expand(S, -1, -1).contiguous()
    uh = norm.u_half.to(u)
    for crit in ("la", "ma", "mc"):
        res = L.reach(u, up, crit, tc, 1)
        e = 1000 * (res.x - tg["x"]).norm(dim=-1)  # [2, S, T]
        e0, e1 = e[0].flatten(), e[1].flatten()
        c, mu = L.candidates(u, tc)
        beta = choose(c, crit)
        va = L.state["v"][L.seeds.view(-1, 1), mu, beta]
        dA = ((u - va) * uh).norm(dim=-1).flatten()
        A = L.pick(c.A, beta)
        cond = L.pick(c.cond, beta).flatten()
        th_c = L.pick(c.theta_centre, beta)
        off = L.pick(c.theta0, beta) - th_c
        theta0, v0 = res.theta[0], res.v[0]
        J = probe_jacobian(up, theta0, v0, 1e-3)  # [S, T, 4, 6]
        e0px = u - v0
        lin = e0px - (J @ (A @ e0px.unsqueeze(-1))).squeeze(-1)
        lin_ratio = ((lin * uh).norm(dim=-1) / (e0px * uh).norm(dim=-1).clamp_min(1e-9)).flatten()
        # oracle fine step: A = pinv(J) at the landing point
        Ao = position_pinv(J)
        th1o = (theta0 + (Ao @ e0px.unsqueeze(-1)).squeeze(-1)).clamp(-1, 1)
        _, x1o = up.observe(th1o)
        e1o = (1000 * (x1o - tg["x"]).norm(dim=-1)).flatten()
        n_cand = c.mask.sum(-1).flatten().float()
        onlim = (theta0.abs() >= 1 - 1e-6).any(-1).flatten()
        print(f"\n== {crit}: e0 mean {e0.mean():.2f}  e1 mean {e1.mean():.3f} median {e1.median():.3f} "
              f"p99 {e1.quantile(0.99):.2f} | oracle-A fine step {e1o.mean():.3f} (median {e1o.median():.3f}, p99 {e1o.quantile(.99):.2f})"
              f" | outside {res.outside[:2].any(0).float().mean():.4f}")
        q = e1.argsort()
        N = e1.numel()
        bins = [(0, .5), (.5, .9), (.9, .95), (.95, .99), (.99, 1.0)]
        print("quantile bin   share_of_sum  e1_mean  e0_mean  oracle_e1  ||u-v^j||px  lin_resid/e0  cond  on_limit  n_cand")
        for a, b in bins:
            idx = q[int(a * N):int(b * N)]
            print(f"{a:.2f}-{b:.2f}      {e1[idx].sum() / e1.sum():6.3f}     {e1[idx].mean():7.3f}  {e0[idx].mean():7.2f}  "
                  f"{e1o[idx].mean():8.3f}  {dA[idx].mean():9.2f}  {lin_ratio[idx].median():10.3f}  {cond[idx].median():6.1f}  "
                  f"{onlim[idx].float().mean():6.3f}  {n_cand[idx].mean():5.1f}")
        # bin by the linearisation distance
        print("by ||u-v^j|| px:  bin    n_share  e1_mean  e0_mean oracle_e1")
        for a, b in [(0, 5), (5, 10), (10, 20), (20, 40), (40, 1e9)]:
            m = (dA >= a) & (dA < b)
            if m.any():
                print(f"   [{a},{b})  {m.float().mean():6.3f}  {e1[m].mean():7.3f}  {e0[m].mean():7.2f}  {e1o[m].mean():7.3f}")


if __name__ == "__main__":
    main()
