"""Sim-to-real (paper §5.2, §5.4): train offline on a calibrated model, deploy on the "true" arm.

    python scripts/sim2real.py --n-train 50000 --seed 0 --trials 0,20,100,500 --out results/

(a) The true plant (vmc_torch.imperfect.make_true_plant: D-H offsets, joint zeros, camera
    placement and sensor noise off the nominal model) is seen by its cameras while the arm
    carries its LED to random configurations; each camera is calibrated with Tsai's method
    (vmc_torch.calibration.calibrate) against the world positions the arm's nominal model gives;
    the calibrated plant = nominal URDF + calibrated rig.
(b) `sc` is trained offline on the calibrated plant (as vmc_torch.train does).
(c) Deployed on the true plant (normaliser unchanged): 20 random targets given as what the true
    cameras see (u = true.observe(theta_target)), coarse + up to --max-fine fine steps; a circle
    (Eq. 35) and a straight line (Eq. 34) specified on the image plane by the true cameras,
    tracked with one fine step per point (lazy arm, from the zero configuration).
(d) Online learning on the true plant (a trial = one reach to a random target, then
    learner.adapt), evaluating (c) after each N in --trials (cumulative).
A Markdown section is written into OUT/REPORT.md (replacing an earlier one from this script).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from vmc_torch.calibration import calibrate, parameter_errors, reprojection_error
from vmc_torch.camera import StereoRig
from vmc_torch.evaluate import track
from vmc_torch.imperfect import calibration_data, make_true_plant
from vmc_torch.learners import UnitPlant
from vmc_torch.paths import conf_dir
from vmc_torch.plant import Plant
from vmc_torch.tasks import ellipse_points, line_points
from vmc_torch.train import build_learner, make_training_data, seed_generators

PAPER = {"fine1_px": 12.0, "steps_1px": 15, "track_px": 8.0}
TARGET = {"fine1_px": 6.0, "steps_1px": 8, "track_px": 4.0}
BEGIN, END = "<!-- sim2real:begin -->", "<!-- sim2real:end -->"


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-train", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=0, help="base seed (network, data, targets)")
    p.add_argument("--n-seeds", type=int, default=1)
    p.add_argument("--trials", default="0,20,100,500", help="online-learning trial counts to evaluate at")
    p.add_argument("--out", default="results/")
    p.add_argument("--model", default="sc")
    p.add_argument("--criterion", default="la")
    p.add_argument("--n-targets", type=int, default=20)
    p.add_argument("--max-fine", type=int, default=30, help="cap on fine steps when counting steps to 1 px")
    p.add_argument("--threshold-px", type=float, default=1.0)
    p.add_argument("--n-path", type=int, default=200, help="points along the circle and the line")
    p.add_argument("--n-calib", type=int, default=300, help="calibration points (LED positions)")
    p.add_argument("--calib-world", choices=("model", "true"), default="model",
                   help="world coordinates paired with the calibration pixels: the arm model's FK "
                        "(what a lab has) or the LED's true position")
    p.add_argument("--plant-seed", type=int, default=1234, help="seed of the true plant's imperfections")
    p.add_argument("--link-mm", type=float, default=3.0)
    p.add_argument("--joint-offset-deg", type=float, default=1.0)
    p.add_argument("--camera-shift-mm", type=float, default=5.0)
    p.add_argument("--camera-rot-deg", type=float, default=0.3)
    p.add_argument("--noise-px", type=float, default=0.3)
    p.add_argument("--no-round", action="store_true", help="do not round measurements to whole pixels")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--modes", default="adapt,anchor",
                   help="online-learning rules to compare: adapt (learner.adapt only, Eq. 26) and/or "
                        "anchor (learner.adapt + the anchors' online rule, RedundantSOM.adapt with online_anchor_eta)")
    p.add_argument("--anchor-eta", type=float, default=0.5, help="anchor-shift rate")
    p.add_argument("--anchor-sigma", type=float, default=1.5, help="anchor-shift lattice neighbourhood width")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    p.add_argument("--report", default="REPORT.md", help="Markdown file (under --out) to write the section into")
    return p.parse_args(argv)


# ------------------------------------------------------------------------------------------ (a)
def calibrated_plant(true, nominal, args, log):
    g = torch.Generator().manual_seed(10_000 + args.seed)
    xw, uv = calibration_data(true, nominal, args.n_calib, g, world=args.calib_world)
    # held-out points to check the calibration (same kind of data, fresh draws)
    xw_t, uv_t = calibration_data(true, nominal, 200, g, world=args.calib_world)
    cams, rows = [], []
    for k, cam in enumerate(nominal.rig.cameras):
        est, rep = calibrate(xw.double(), uv[k].double(), width=cam.width, height=cam.height,
                             dx=float(cam.dx), dy=float(cam.dy), name=cam.name)
        true_cam = true.rig.cameras[k]
        # against the noise-free true projection of the true LED positions
        held = reprojection_error(est, xw_t.double(), uv_t[k].double())
        perr = parameter_errors(est, true_cam)
        perr_nom = parameter_errors(cam, true_cam)
        rows.append({"camera": cam.name, "n_points": rep["n_points"], "train_px": rep["train_px"],
                     "heldout_px": held, "param_err": perr, "nominal_param_err": perr_nom,
                     "lm": {k2: rep["lm"][k2] for k2 in ("iterations", "reason")}})
        cams.append(est)
        log(f"calibrated {cam.name}: train {rep['train_px']['mean']:.3f} px mean, held-out "
            f"{held['mean']:.3f} px; eye {perr['eye_mm']:.1f} mm from the true one (nominal "
            f"{perr_nom['eye_mm']:.1f} mm)")
    rig = StereoRig(cams)
    plant = Plant(nominal.robot, rig, nominal.box_lo.tolist(), nominal.box_hi.tolist())
    return plant, rows


# ------------------------------------------------------------------------------------------ (b)
def train(cal, args, log):
    device, dtype = cal.device, cal.dtype
    m = OmegaConf.load(conf_dir() / "model" / f"{args.model}.yaml")
    seeds = [args.seed + k for k in range(args.n_seeds)]
    theta, x, u = make_training_data(cal, seeds, args.n_train, device)
    learner = build_learner(m, args.n_seeds, args.n_train, cal.n_joints, device, dtype)
    learner.init_state(seed_generators(seeds, device, 0))
    norm = cal.normaliser
    uplant = UnitPlant(cal, limiter=m.limiter, generator=seed_generators([args.seed], device, 3)[0])
    per_seed = [learner.draw_streams(args.n_train, g) for g in seed_generators(seeds, device, 2)]
    streams = {k: torch.stack([p[k] for p in per_seed]) for k in (per_seed[0] if per_seed else {})}
    t0 = time.perf_counter()
    learner.fit(norm.u_to_unit(u), norm.theta_to_unit(theta), uplant, x_train=x, streams=streams)
    sec = time.perf_counter() - t0
    log(f"trained {args.model} x{args.n_seeds} on {args.n_train} calibrated-model samples in {sec:.0f} s")
    return learner, m, sec


# ------------------------------------------------------------------------------------------ (c)
def make_tasks(true, args):
    """Fixed evaluation targets and image-plane paths on the true plant."""
    g = torch.Generator().manual_seed(20_000 + args.seed)
    theta_t, x_t, _ = true.sample_workspace(args.n_targets, g)
    theta_c, _, _ = true.sample_workspace(args.n_targets, g)
    u_t = true.observe(theta_t, g)  # what the true cameras see of the target (noisy, rounded)
    paths = {"circle": ellipse_points(args.n_path), "line": line_points(args.n_path)}
    for name, pts in paths.items():
        pts = pts.to(true.dtype)
        if not bool(true.valid(pts).all()):
            raise SystemExit(f"error: the {name} leaves the true plant's box or images")
        paths[name] = pts
    return {"theta": theta_t, "x": x_t, "u": u_t, "theta_current": theta_c}, paths


def evaluate(learner, uplant, targets, paths, args, seed_offset):
    """-> dict of the deployment metrics (means over seeds and targets)."""
    norm, true = uplant.norm, uplant.plant
    uplant.generator = torch.Generator().manual_seed(30_000 + args.seed + seed_offset)
    S = learner.n_seeds
    u = norm.u_to_unit(targets["u"]).expand(S, -1, -1)
    tc = norm.theta_to_unit(targets["theta_current"]).expand(S, -1, -1)
    r = learner.reach(u, uplant, args.criterion, tc, args.max_fine)
    err = ((r.v + 1) * norm.u_half - targets["u"]).norm(dim=-1)  # [k+1, S, T] seen px
    # noise-free: where the true arm really is vs where the target really is
    clean = (true.image(norm.theta_from_unit(r.theta)) - true.image(targets["theta"])).norm(dim=-1)
    mm = 1000 * (r.x - targets["x"]).norm(dim=-1)
    ok = err <= args.threshold_px + 1e-6
    reached = ok.any(0)  # [S, T]
    first = torch.where(reached, ok.to(torch.int64).argmax(0), torch.full_like(reached, args.max_fine, dtype=torch.int64))
    steps = first.to(torch.float64)
    out = {"coarse_px": float(err[0].mean()), "fine1_px": float(err[1].mean()),
           "fine1_px_median": float(err[1].median()), "fine1_clean_px": float(clean[1].mean()),
           "fine1_mm": float(mm[1].mean()), "final_px": float(err[-1].mean()),
           # median with never-reached targets counted as never (inf: the median is inf if half never got there)
           "steps_1px_median": float(torch.where(reached, steps, torch.full_like(steps, float("inf"))).median()),
           "steps_1px_mean": float(steps[reached].mean()) if bool(reached.any()) else float("nan"),
           "steps_1px_mean_capped": float(steps.mean()),
           "reach_1px_frac": float(reached.to(torch.float64).mean()),
           "moves_mean": float(r.moves.mean()) if r.moves is not None else float("nan")}
    for name, pts in paths.items():
        e, _ = track(learner, uplant, pts, args.criterion, 1, False, False, 1.0)
        px = e["pixel"][1]  # [S, P] seen px after the one fine step
        out[f"{name}_px"] = float(px.mean())
        out[f"{name}_px_from2"] = float(px[:, 1:].mean())  # without the first point (from theta = 0)
        out[f"{name}_px_p95"] = float(torch.quantile(px.flatten().double(), 0.95))
        out[f"{name}_coarse_px"] = float(e["pixel"][0].mean())
    return out


# ------------------------------------------------------------------------------------------ (d)
@torch.no_grad()
def online(learner, uplant, true, n, args, state, mode="adapt"):
    """n more trials of online learning: reach a random target (seen by the true cameras), adapt
    (and, mode "anchor", shift the anchors)."""
    norm = uplant.norm
    g = state.setdefault("g", torch.Generator().manual_seed(40_000 + args.seed))
    S = learner.n_seeds
    for _ in range(n):
        theta_t, _, _ = true.sample_workspace(1, g)
        u = norm.u_to_unit(true.observe(theta_t, g)).expand(S, 1, -1)
        tc = state.get("theta_c")
        if tc is None:
            tc = norm.theta_to_unit(true.sample_workspace(1, g)[0]).expand(S, 1, -1)
        uplant.generator = g
        r = learner.reach(u, uplant, args.criterion, tc, 1)
        # mode "anchor": RedundantSOM.adapt also moves the anchors (online_anchor_eta > 0)
        learner.online_anchor_eta = args.anchor_eta if mode == "anchor" else 0.0
        learner.online_anchor_sigma = args.anchor_sigma
        learner.adapt(u, r, uplant, args.criterion, tc)
        state["theta_c"] = r.theta[-1]  # lazy arm: the next trial starts where this one ended


# ------------------------------------------------------------------------------------------ report
def fmt(v, nd=1):
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def verdict(v, target):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "not met"
    return ("met, and half of it" if v <= target / 2 else "met") if v <= target else "not met"


def report_md(args, cmd, true, calib, train_sec, results, n_train_used, wall):
    imp = true.imperfection
    L = [BEGIN, "## Sim-to-real: offline on a calibrated model, online on the true arm (§5.2, §5.4)", "",
         "Command (from the repository root):", "", "```", cmd, "```", "",
         f"Model `{args.model}`, {args.n_seeds} seed(s), trained on {n_train_used} samples of the calibrated "
         f"model in {train_sec:.0f} s (CPU, 1 thread, shared machine); whole run {wall:.0f} s. "
         f"Criterion `{args.criterion}` (lazy arm). Pixel errors are 4-D norms (x1, y1, x2, y2) in px of "
         f"320x240 images, measured as the true cameras see them (with the sensor noise and rounding) "
         f"unless marked noise-free.", "",
         "### The true plant (vmc_torch.imperfect.make_true_plant)", "",
         f"Seeded (`--plant-seed {args.plant_seed}`); every perturbed quantity has exactly the configured "
         "magnitude with a random sign.", "",
         "| imperfection | magnitude | drawn |", "|---|---|---|",
         f"| D-H link offsets d1, d3, d5, d7 | ±{imp['link_mm']:g} mm | "
         + ", ".join(f"{k} {v:+.0f}" for k, v in imp["link_delta_mm"].items()) + " mm |",
         f"| joint zero offsets (arm at theta + offset) | ±{imp['joint_offset_deg']:g} deg | "
         + ", ".join(f"{v:+.0f}" for v in imp["joint_offset_deg_drawn"]) + " deg |"]
    for cd in imp["camera_delta"]:
        L.append(f"| camera `{cd['name']}` rx, ry, rz / tx, ty, tz | ±{imp['camera_rot_deg']:g} deg / "
                 f"±{imp['camera_shift_mm']:g} mm | "
                 + ", ".join(f"{cd.get(k + '_deg', 0):+.1f}" for k in ("rx", "ry", "rz")) + " deg; "
                 + ", ".join(f"{cd.get(k + '_mm', 0):+.0f}" for k in ("tx", "ty", "tz")) + " mm |")
    L += [f"| sensor | {imp['noise_px']:g} px Gaussian centroid noise, rounding {'on' if imp['round_px'] else 'off'} | |",
          "", f"Mean distance between true and nominal models over uniform joint draws: "
          f"{calib['gap_mm']:.1f} mm at the end effector, {calib['gap_px']:.1f} px in the images "
          f"(nominal model vs true plant, noise-free); calibrated model vs true plant: "
          f"{calib['gap_cal_px']:.1f} px.", "",
          "### Calibration (Tsai, vmc_torch.calibration.calibrate)", "",
          f"{args.n_calib} LED positions per camera, pixels measured by the true cameras (noise as above); world "
          f"coordinates from the arm's **{'nominal model (what a lab has)' if args.calib_world == 'model' else 'true positions (exact external measurement)'}**. "
          "Reprojection errors are Euclidean per camera (px); held-out: 200 fresh positions of the same kind.", "",
          "| camera | fit mean / max (px) | held-out mean / max (px) | eye error calibrated (mm) | eye error nominal (mm) | rotation error calibrated / nominal (deg) |",
          "|---|---|---|---|---|---|"]
    for c in calib["cameras"]:
        L.append(f"| {c['camera']} | {c['train_px']['mean']:.2f} / {c['train_px']['max']:.2f} | "
                 f"{c['heldout_px']['mean']:.2f} / {c['heldout_px']['max']:.2f} | {c['param_err']['eye_mm']:.1f} | "
                 f"{c['nominal_param_err']['eye_mm']:.1f} | {math.degrees(c['param_err']['rotation_rad']):.2f} / "
                 f"{math.degrees(c['nominal_param_err']['rotation_rad']):.2f} |")
    L += ["", "### Deployment on the true plant, and online learning", "",
          f"{args.n_targets} random targets (u = what the true cameras see of a reachable pose); coarse step, then up to "
          f"{args.max_fine} fine steps. Steps to {args.threshold_px:g} px: fine steps until the seen 4-D error is "
          f"<= {args.threshold_px:g} px: median over all targets (a target that never got there counts as never), mean "
          f"over the targets that got there, and `capped` = mean over all, the others counted as {args.max_fine}. Circle (Eq. 35) and line (Eq. 34): {args.n_path} points each, projected through the "
          "true cameras (so specified on the image plane), tracked in order with one fine step per point, lazy arm "
          "from the zero configuration; mean seen px after the fine step (in brackets: without the first point, "
          "which starts from theta = 0). Online trials: one reach (coarse + 1 fine) to a random target (lazy arm, "
          "from where the last trial ended), then the online rule; counts are cumulative; evaluation itself does not learn.", "",
          "Online rules: **adapt** = `learner.adapt` only (the library's online learning, Eq. 26 on the chosen "
          "sub-cluster's Jacobian); **anchor** = `learner.adapt` with `online_anchor_eta` > 0 (the coarse "
          f"error of each trial shifts the image anchors v^j of similar sub-clusters around the winner, rate "
          f"{args.anchor_eta:g}, lattice width {args.anchor_sigma:g}; no extra robot move).", ""]
    for mode, rows in results.items():
        L += [f"**{mode}**", "",
              "| online trials | coarse px | 1 fine step px (median) | noise-free px | mm | steps to 1 px median / mean / capped | reach 1 px | circle px | line px |",
              "|---|---|---|---|---|---|---|---|---|"]
        for n, r in rows:
            L.append(f"| {n} | {fmt(r['coarse_px'])} | {fmt(r['fine1_px'])} ({fmt(r['fine1_px_median'])}) | {fmt(r['fine1_clean_px'])} | "
                     f"{fmt(r['fine1_mm'])} | {fmt(r['steps_1px_median'], 0)} / {fmt(r['steps_1px_mean'])} / {fmt(r['steps_1px_mean_capped'])} | "
                     f"{100 * r['reach_1px_frac']:.0f} % | {fmt(r['circle_px'])} ({fmt(r['circle_px_from2'])}) | "
                     f"{fmt(r['line_px'])} ({fmt(r['line_px_from2'])}) |")
        L.append("")
    first = next(iter(results.values()))[0]
    n0 = first[0]
    first = first[1]
    lasts = [(m_, rs[-1][0], rs[-1][1]) for m_, rs in results.items()]
    head = " | ".join(f"{m_} N={n}" for m_, n, _ in lasts)
    L += ["### Against the paper and the targets", "",
          f"| quantity | paper (real arm, §5.4) | target | aim (half) | N={n0} | {head} | target met? (N={n0} / " + " / ".join(m_ for m_, _, _ in lasts) + ") |",
          "|---|---|---|---|---|" + "---|" * len(lasts) + "---|"]

    def line(label, key, paper, target, extra=None, all_reach=False):
        rs = [first] + [r for _, _, r in lasts]
        vals = [r[key] for r in rs]
        shown = [fmt(v) + (extra(r) if extra else "") for v, r in zip(vals, rs)]
        # a mean that counts never-reached targets as the cap is only a pass if every target got there
        ver = " / ".join(verdict(v if (not all_reach or r["reach_1px_frac"] == 1.0) else float("nan"), target)
                         for v, r in zip(vals, rs))
        return f"| {label} | {paper:g} | <= {target:g} | <= {target / 2:g} | " + " | ".join(shown) + f" | {ver} |"

    reach = lambda r: f" ({100 * r['reach_1px_frac']:.0f} % reach 1 px)"
    L += [line("px after one fine step (20 targets, mean)", "fine1_px", PAPER["fine1_px"], TARGET["fine1_px"]),
          line("fine steps to 1 px, median (not reached = never)", "steps_1px_median", PAPER["steps_1px"], TARGET["steps_1px"], reach),
          line("fine steps to 1 px, mean (not reached = cap)", "steps_1px_mean_capped", PAPER["steps_1px"], TARGET["steps_1px"],
               all_reach=True),
          line("circle on the image plane, mean px", "circle_px", PAPER["track_px"], TARGET["track_px"]),
          line("line on the image plane, mean px", "line_px", PAPER["track_px"], TARGET["track_px"]),
          "", "The paper's 15 steps is an average; the mean here counts a target that never got to 1 px within "
          f"the cap as {args.max_fine} steps, and is judged met only if every target got there.", END, ""]
    return "\n".join(L)


def write_report(path: Path, section: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.is_file() else "# Results\n\n"
    if BEGIN in old and END in old:
        a, b = old.index(BEGIN), old.index(END) + len(END)
        new = old[:a] + section.rstrip("\n") + old[b:]
    else:
        new = old.rstrip("\n") + "\n\n" + section
    path.write_text(new)


def main(argv=None) -> None:
    args = parse(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    log = lambda s: print(f"[{time.perf_counter() - t_start:6.0f} s] {s}", flush=True)
    try:
        trials = sorted({int(t) for t in args.trials.split(",") if t.strip()})
    except ValueError:
        raise SystemExit(f"error: --trials must be comma-separated integers, got {args.trials!r}")
    if not trials or trials[0] < 0:
        raise SystemExit("error: --trials needs counts >= 0")
    dtype = getattr(torch, args.dtype)
    nominal = Plant.default(dtype=dtype)
    true = make_true_plant(nominal, link_mm=args.link_mm, joint_offset_deg=args.joint_offset_deg,
                           camera_shift_mm=args.camera_shift_mm, camera_rot_deg=args.camera_rot_deg,
                           noise_px=args.noise_px, round_px=not args.no_round,
                           generator=torch.Generator().manual_seed(args.plant_seed))
    # (a)
    cal, cams = calibrated_plant(true, nominal, args, log)
    th = nominal.sample_joints(20_000, torch.Generator().manual_seed(7))
    keep = true.valid(true.position(th)) & nominal.valid(nominal.position(th))
    th = th[keep]
    calib = {"cameras": cams,
             "gap_mm": float(1000 * (true.position(th) - nominal.position(th)).norm(dim=-1).mean()),
             "gap_px": float((true.image(th) - nominal.image(th)).norm(dim=-1).mean()),
             "gap_cal_px": float((true.image(th) - cal.image(th)).norm(dim=-1).mean())}
    log(f"model gap: nominal {calib['gap_mm']:.1f} mm / {calib['gap_px']:.1f} px, calibrated {calib['gap_cal_px']:.1f} px")
    # (b)
    learner, m, train_sec = train(cal, args, log)
    # (c), (d)
    for a, b in ((cal.lower, true.lower), (cal.upper, true.upper), (cal.rig.image_size, true.rig.image_size)):
        assert torch.equal(a, b), "the true plant must have the calibrated model's limits and image size"
    uplant = UnitPlant(true, limiter=m.limiter)
    uplant.norm = cal.normaliser  # the normaliser the network was trained with
    targets, paths = make_tasks(true, args)
    # the same network on the calibrated model itself, for reference (what simulation promises)
    ucal = UnitPlant(cal, limiter=m.limiter)
    ref_targets = dict(targets)
    ref_targets["u"] = cal.image(targets["theta"])
    ref = evaluate(learner, ucal, ref_targets, {}, args, 0)
    log(f"on the calibrated model itself: 1 fine step {ref['fine1_px']:.2f} px, steps to 1 px "
        f"{ref['steps_1px_mean_capped']:.1f}")
    modes = [m_ for m_ in args.modes.split(",") if m_]
    if not modes or any(m_ not in ("adapt", "anchor") for m_ in modes):
        raise SystemExit(f"error: --modes takes adapt and/or anchor, got {args.modes!r}")
    trained = {k: v.clone() for k, v in learner.state.items()}
    results = {}
    for mode in modes:
        learner.state = {k: v.clone() for k, v in trained.items()}
        learner._cond = None
        rows, state, done = [], {}, 0
        results[mode] = rows
        for n in trials:
            online(learner, uplant, true, n - done, args, state, mode)
            done = n
            if n == 0 and mode != modes[0]:  # nothing learnt yet: the same as the first mode's row
                rows.append((n, results[modes[0]][0][1]))
                continue
            r = evaluate(learner, uplant, targets, paths, args, 0)
            rows.append((n, r))
            log(f"{mode} N={n}: coarse {r['coarse_px']:.1f} px, 1 fine {r['fine1_px']:.2f} px, steps to 1 px "
                f"{r['steps_1px_mean_capped']:.1f} ({100 * r['reach_1px_frac']:.0f} %), circle {r['circle_px']:.2f} px, "
                f"line {r['line_px']:.2f} px")
    wall = time.perf_counter() - t_start
    cmd = "python scripts/sim2real.py " + " ".join(sys.argv[1:] if argv is None else argv)
    section = report_md(args, cmd, true, calib, train_sec, results, args.n_train, wall)
    section = section.replace(END, f"\nReference, the same network on the calibrated model it was trained on "
                                   f"(same targets, noise-free): coarse {ref['coarse_px']:.1f} px, one fine step "
                                   f"{ref['fine1_px']:.2f} px, fine steps to 1 px {ref['steps_1px_mean_capped']:.1f} "
                                   f"(capped mean), {100 * ref['reach_1px_frac']:.0f} % reach 1 px.\n" + END)
    out = Path(args.out)
    write_report(out / args.report, section)
    if args.json:
        Path(args.json).write_text(json.dumps(
        {"args": vars(args), "imperfection": true.imperfection, "calibration": calib, "train_seconds": train_sec,
             "reference_calibrated": ref, "rows": {m_: [{"trials": n, **r} for n, r in rs] for m_, rs in results.items()}}, indent=2, default=float))
    print(section)


if __name__ == "__main__":
    main()
