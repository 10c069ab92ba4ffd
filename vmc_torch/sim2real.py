"""Sim-to-real (paper §5.2, §5.4): train offline on a calibrated model, deploy on the "true" arm.

(a) The true plant (vmc_torch.imperfect.make_true_plant: D-H offsets, joint zeros, camera
    placement and sensor noise off the nominal model) is seen by its cameras while the arm
    carries its LED to random configurations; each camera is calibrated with Tsai's method
    (vmc_torch.calibration.calibrate) against the world positions the arm's nominal model gives;
    the calibrated plant = nominal URDF + calibrated rig.
(b) The learner is trained offline on the calibrated plant (vmc_torch.pipeline.train).
(c) Deployed on the true plant (the network keeps the calibrated plant's normalisation): random
    targets given as what the true cameras see, coarse + up to max_fine fine steps; a circle
    (Eq. 35) and a straight line (Eq. 34) specified on the image plane by the true cameras,
    tracked with one fine step per point (lazy arm, from the zero configuration) in sc's
    tracking mode (vmc_torch.tracking; Settings.tracking="reach": a reach per point, the paper's).
(d) Online learning on the true plant (a trial = one reach to a random target, then
    learner.adapt), evaluating (c) after each trial count (cumulative).
(e) The model-based reference `ibvs` on the same calibrated model, deployed as in (c).

Settings.real="rendered": the true plant is pybullet's (vmc_torch.render, the [sim] extra): the
arm `arm`'s URDF with its LED, rendered by cameras placed off the nominal rig by
camera_shift_mm / camera_rot_deg (the arm's links and joint zeros are the URDF's: link_mm,
joint_offset_deg and the sensor noise do not apply; the sensor is the LED's measured centroid).
(a) calibrates from rendered detections (world points from pybullet's link state), the targets
are the LED's measured pixels, and a look whose LED is not seen is never a number: a target
with one is dropped (targets_lost_share), a path's point with one too (tracking.seen_points:
<path>_points_dropped_share), and an online trial with one has its adapt undone for that seed
(trials_undone_share).

`sim2real(...)` returns a dict of every number; `report_markdown(result)` renders it.
`scripts/sim2real.py` is the command line.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, List, Sequence

import torch

from . import pipeline
from .calibration import calibrate, parameter_errors, reprojection_error
from .camera import StereoRig
from .errors import ConfigError, DataError
from .imperfect import calibration_data, make_true_plant
from .learners import UnitPlant
from .metrics import reach_errors
from .plant import Plant
from .tasks import ellipse_points, line_points

PAPER = {"fine1_px": 12.0, "steps_1px": 15, "track_px": 8.0}
TARGET = {"fine1_px": 6.0, "steps_1px": 8, "track_px": 4.0}
BEGIN, END = "<!-- sim2real:begin -->", "<!-- sim2real:end -->"
MODES = ("adapt", "anchor")
REALS = ("imperfect", "rendered")


@dataclass
class Settings:
    """Everything a sim2real run is made from (defaults: the REPORT.md run)."""

    n_train: int = 50_000
    seed: int = 0  # base seed (network, data, targets)
    n_seeds: int = 1
    trials: Sequence[int] = (0, 20, 100, 500)  # online-learning trial counts to evaluate at
    model: str = "sc"
    criterion: str = "la"
    n_targets: int = 20
    max_fine: int = 30  # cap on fine steps when counting steps to 1 px
    threshold_px: float = 1.0
    n_path: int = 200  # points along the circle and the line
    tracking: str = "track"  # the circle and the line: track (vmc_torch.tracking's tracking mode; sc) | reach (a reach per point, the paper's protocol)
    n_calib: int = 300  # calibration points (LED positions)
    calib_world: str = "model"  # world coordinates of the calibration: the arm model's FK, or "true"
    plant_seed: int = 1234  # seed of the true plant's imperfections
    link_mm: float = 3.0
    joint_offset_deg: float = 1.0
    camera_shift_mm: float = 5.0
    camera_rot_deg: float = 0.3
    noise_px: float = 0.3
    round_px: bool = True
    modes: Sequence[str] = MODES  # adapt: learner.adapt (Eq. 26); anchor: adapt + the anchors' online rule
    anchor_eta: float = 0.5  # anchor-shift rate (mode anchor)
    anchor_sigma: float = 1.5  # anchor-shift lattice width (mode anchor)
    real: str = "imperfect"  # the true plant: imperfect (vmc_torch.imperfect) | rendered (pybullet renders it: vmc_torch.render)
    arm: str = "powercube"  # real=rendered: the arm (vmc_torch.render.ARMS)
    ibvs: bool = True  # (e): the model-based reference on the same calibrated model

    def check(self) -> None:
        if self.real not in REALS:
            raise ConfigError(f"real must be one of {', '.join(REALS)}, got {self.real!r}")
        if not self.trials or min(self.trials) < 0:
            raise ConfigError(f"trials must be counts >= 0, got {list(self.trials)}")
        if not self.modes or any(m not in MODES for m in self.modes):
            raise ConfigError(f"modes take {' and/or '.join(MODES)}, got {list(self.modes)}")
        if self.tracking not in ("track", "reach"):
            raise ConfigError(f"tracking must be 'track' or 'reach', got {self.tracking!r}")
        if self.calib_world not in ("model", "true"):
            raise ConfigError(f"calib_world must be 'model' or 'true', got {self.calib_world!r}")


# ------------------------------------------------------------------------------------------ (a)
def calibrated_plant(true: Plant, nominal: Plant, n_calib: int, seed: int, world: str = "model", log=print,
                     detections=None):
    """Tsai-calibrate each camera from LED positions the true cameras see -> (plant, per-camera rows).
    detections(n, generator) -> (xw [n, 3] m, uv [2, n, 2] px): the points (default: what the true
    plant's cameras see, imperfect.calibration_data); `true`'s rig is what they are judged against."""
    g = torch.Generator().manual_seed(10_000 + seed)
    draw = detections or (lambda n, gen: calibration_data(true, nominal, n, gen, world=world))
    xw, uv = draw(n_calib, g)
    # held-out points to check the calibration (same kind of data, fresh draws)
    xw_t, uv_t = draw(200, g)
    cams, rows = [], []
    for k, cam in enumerate(nominal.rig.cameras):
        est, rep = calibrate(xw.double(), uv[k].double(), width=cam.width, height=cam.height,
                             dx=float(cam.dx), dy=float(cam.dy), name=cam.name)
        true_cam = true.rig.cameras[k]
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
    return Plant(nominal.robot, StereoRig(cams), nominal.box_lo.tolist(), nominal.box_hi.tolist()), rows


def sees(plant) -> bool:
    """Whether a plant's looks can be unseen (vmc_torch.render.RenderedPlant: look() -> visible)."""
    return hasattr(plant, "look")


# ------------------------------------------------------------------------------------------ (c)
def deployment_tasks(true: Plant, n_targets: int, n_path: int, seed: int):
    """Fixed targets (what the true cameras see of reachable poses) and image-plane paths."""
    g = torch.Generator().manual_seed(20_000 + seed)
    if sees(true):  # rendered: the LED's measured pixels at poses where both cameras see it
        theta_t, x_t, u_t = true.sample_workspace(n_targets, g)
        theta_c, _, _ = true.model.sample_workspace(n_targets, g)
    else:
        theta_t, x_t, _ = true.sample_workspace(n_targets, g)
        theta_c, _, _ = true.sample_workspace(n_targets, g)
        u_t = true.observe(theta_t, g)  # noisy, rounded
    paths = {"circle": ellipse_points(n_path), "line": line_points(n_path)}
    for name, pts in paths.items():
        pts = pts.to(true.dtype)
        if not bool(getattr(true, "model", true).valid(pts).all()):
            raise ConfigError(f"the {name} leaves the true plant's box or images")
        paths[name] = pts
    return {"theta": theta_t, "x": x_t, "u": u_t, "theta_current": theta_c}, paths


def deployment_metrics(learner, uplant: UnitPlant, targets, paths, criterion: str, max_fine: int,
                       threshold_px: float, noise_seed: int, tracking: str = "track") -> Dict[str, float]:
    """Reach the targets (coarse + max_fine fine steps) and track the paths on uplant's plant ->
    the deployment figures (means over seeds and targets). tracking: the paths in sc's tracking
    mode (vmc_torch.tracking, its defaults), or "reach" (a reach per point, the paper's protocol).
    A plant whose looks can be unseen (rendered): the figures are over the targets and path points
    no seed had an unseen look at, and the shares dropped are given."""
    from .tracking import TrackOptions, seen_points, track_path

    norm, true = uplant.norm, uplant.plant
    rendered = sees(true)
    S = learner.n_seeds
    u = norm.u_to_unit(targets["u"]).expand(S, -1, -1)
    tc = norm.theta_to_unit(targets["theta_current"]).expand(S, -1, -1)
    out = {}
    if rendered:
        from .metrics import TARGET_DIM
        from .render import RenderedUnitPlant

        noisy = RenderedUnitPlant(true, limiter=uplant.limiter, normaliser=norm)
        noisy.track(u.shape[:-1])
        r = learner.reach(u, noisy, criterion, tc, max_fine)
        keep = (~noisy.tainted.any(0)).nonzero().squeeze(-1)  # [T']: no seed's reach had an unseen look
        if keep.numel() == 0:
            raise DataError(f"rendered plant: every one of the {u.shape[1]} targets had a look whose LED was not seen")
        out["targets_lost_share"] = 1.0 - keep.numel() / u.shape[1]
        e = {k: v.index_select(TARGET_DIM[k], keep) for k, v in
             reach_errors(r, targets["x"], targets["u"], norm.u_half).items()}
        # noise-free: the twin's projection of pybullet's LED position (not the centroid), arm vs target
        clean = (true.project(r.x.index_select(-2, keep)) - true.project(targets["x"][keep])).norm(dim=-1)
    else:
        noisy = UnitPlant(true, limiter=uplant.limiter, generator=torch.Generator().manual_seed(noise_seed),
                          normaliser=norm)
        r = learner.reach(u, noisy, criterion, tc, max_fine)
        e = reach_errors(r, targets["x"], targets["u"], norm.u_half)
        # noise-free: where the true arm really is vs where the target really is
        clean = (true.image(norm.theta_from_unit(r.theta)) - true.image(targets["theta"])).norm(dim=-1)
    err, mm = e["pixel"], e["cartesian_mm"]  # [k+1, S, T]: seen px, true mm
    ok = err <= threshold_px + 1e-6
    reached = ok.any(0)  # [S, T]
    first = torch.where(reached, ok.to(torch.int64).argmax(0), torch.full_like(reached, max_fine, dtype=torch.int64))
    steps = first.to(torch.float64)
    out = {**out, "coarse_px": float(err[0].mean()), "fine1_px": float(err[1].mean()),
           "fine1_px_median": float(err[1].median()), "fine1_clean_px": float(clean[1].mean()),
           "fine1_mm": float(mm[1].mean()), "final_px": float(err[-1].mean()),
           # median with never-reached targets counted as never (inf if half never got there)
           "steps_1px_median": float(torch.where(reached, steps, torch.full_like(steps, float("inf"))).median()),
           "steps_1px_mean": float(steps[reached].mean()) if bool(reached.any()) else float("nan"),
           "steps_1px_mean_capped": float(steps.mean()),
           "reach_1px_frac": float(reached.to(torch.float64).mean()),
           "moves_mean": float(e["robot_moves"].mean())}
    for name, pts in paths.items():
        first = slice(1, None)  # the points after the first (which starts from theta = 0)
        if tracking == "track" and learner.name == "sc":
            x = pts.to(device=true.device, dtype=true.dtype)
            te, th, extra = next(iter(track_path(learner, noisy, true.project(x), x, [criterion], 1, False, TrackOptions(),
                                                 closed=name == "circle").values()))
            if rendered:
                te, keep = seen_points(te, extra["unseen"])
                out[f"{name}_points_dropped_share"] = 1.0 - keep.numel() / extra["unseen"].shape[1]
                first = keep != 0
                extra["pixel_true"] = extra["pixel_true"][:, keep]
            # noise-free: where the arm really is
            out[f"{name}_px_true"] = float(extra["pixel_true"].mean()) if extra["pixel_true"].numel() else float("nan")
            out[f"{name}_max_joint_step_rad"] = float((th[:, 1:] - th[:, :-1]).abs().max())
        elif rendered:  # pipeline.track's work, keeping which points had an unseen look
            x = pts.to(device=true.device, dtype=true.dtype)
            te, _, extra = next(iter(track_path(learner, noisy, true.project(x), x, [criterion], 1, False,
                                                TrackOptions(mode="reach", neighbourhood=False)).values()))
            te, keep = seen_points(te, extra["unseen"])
            out[f"{name}_points_dropped_share"] = 1.0 - keep.numel() / extra["unseen"].shape[1]
            first = keep != 0
        else:
            te, _ = pipeline.track(learner, noisy, pts, criterion, 1, False, False, 1.0)
        if te["pixel"].shape[-1] == 0:  # rendered: every point had an unseen look
            out.update({f"{name}_{k}": float("nan") for k in ("px", "px_from2", "px_p95", "coarse_px", "px_true")})
            continue
        px = te["pixel"][1]  # [S, P] seen px after the one fine step
        out[f"{name}_px"] = float(px.mean())
        out[f"{name}_px_from2"] = float(px[:, first].mean())  # without the first point (from theta = 0)
        out[f"{name}_px_p95"] = float(torch.quantile(px.flatten().double(), 0.95))
        out[f"{name}_coarse_px"] = float(te["pixel"][0].mean())
    return out


# ------------------------------------------------------------------------------------------ (d)
@torch.no_grad()
def online_trials(learner, uplant: UnitPlant, n: int, criterion: str, state: Dict, seed: int) -> None:
    """n more trials of online learning on uplant's plant: reach a random target (seen by its
    cameras), then learner.adapt; `state` carries the stream and where the arm was left. A plant
    whose looks can be unseen (rendered): a trial with an unseen look (its reach or its adapt) has
    its adapt undone for that seed (render.restore_seeds); state["undone"] / state["seed_trials"]
    count them."""
    norm, true = uplant.norm, uplant.plant
    g = state.setdefault("g", torch.Generator().manual_seed(40_000 + seed))
    rendered = sees(true)
    if rendered:
        from .render import RenderedUnitPlant, restore_seeds

        trial = RenderedUnitPlant(true, limiter=uplant.limiter, normaliser=norm)
    else:
        trial = UnitPlant(true, limiter=uplant.limiter, generator=g, normaliser=norm)
    S = learner.n_seeds
    for _ in range(n):  # trials are sequential: each starts where the last ended
        if rendered:  # a target the cameras see: the LED's measured pixels (unseen draws skipped)
            u = norm.u_to_unit(true.sample_workspace(1, g)[2]).expand(S, 1, -1)
        else:
            theta_t, _, _ = true.sample_workspace(1, g)
            u = norm.u_to_unit(true.observe(theta_t, g)).expand(S, 1, -1)
        tc = state.get("theta_c")
        if tc is None:
            tc = norm.theta_to_unit(getattr(true, "model", true).sample_workspace(1, g)[0]).expand(S, 1, -1)
        if rendered:
            trial.track((S, 1))
            before = learner.state_dict()
        r = learner.reach(u, trial, criterion, tc, 1)
        learner.adapt(u, r, trial, criterion, tc)
        if rendered:
            bad = trial.tainted[:, 0]  # [S] (host sync: the plant renders on the host)
            if bool(bad.any()):
                restore_seeds(learner.state, before, bad)
                learner.state_changed()
            state["undone"] = state.get("undone", 0) + int(bad.sum())
            state["seed_trials"] = state.get("seed_trials", 0) + S
        state["theta_c"] = r.theta[-1]  # lazy arm


def sim2real(settings: Settings = Settings(), dtype=torch.float32, log=print, command: str = "") -> Dict:
    """(a)-(e) of the module docstring -> a dict of every figure (see report_markdown)."""
    s = settings
    s.check()
    t_start = time.perf_counter()
    if s.real == "rendered":  # `true`: the rendered plant's analytic twin (its rig), `real`: pybullet's
        from .render import calibration_detections

        nominal, real, imperfection = rendered_plants(s, dtype)
        true = real.model
        # world points: pybullet's link state of the LED (= the URDF's FK to 1e-4 mm: calib_world moot)
        cal, cams = calibrated_plant(true, nominal, s.n_calib, s.seed, s.calib_world, log,
                                     detections=lambda n, g: calibration_detections(real, n, g))
    else:
        nominal = Plant.default(dtype=dtype)
        true = make_true_plant(nominal, link_mm=s.link_mm, joint_offset_deg=s.joint_offset_deg,
                               camera_shift_mm=s.camera_shift_mm, camera_rot_deg=s.camera_rot_deg,
                               noise_px=s.noise_px, round_px=s.round_px,
                               generator=torch.Generator().manual_seed(s.plant_seed))
        real, imperfection = true, true.imperfection
        cal, cams = calibrated_plant(true, nominal, s.n_calib, s.seed, s.calib_world, log)
    th = nominal.sample_joints(20_000, torch.Generator().manual_seed(7))
    th = th[true.valid(true.position(th)) & nominal.valid(nominal.position(th))]
    calib = {"cameras": cams,
             "gap_mm": float(1000 * (true.position(th) - nominal.position(th)).norm(dim=-1).mean()),
             "gap_px": float((true.image(th) - nominal.image(th)).norm(dim=-1).mean()),
             "gap_cal_px": float((true.image(th) - cal.image(th)).norm(dim=-1).mean())}
    log(f"model gap: nominal {calib['gap_mm']:.1f} mm / {calib['gap_px']:.1f} px, calibrated {calib['gap_cal_px']:.1f} px")
    run = pipeline.train(cal, {"name": s.model}, [s.seed + k for k in range(s.n_seeds)], s.n_train, workers=1)
    log(f"trained {s.model} x{s.n_seeds} on {s.n_train} calibrated-model samples in {run.train_seconds:.0f} s")
    for a, b in ((cal.lower, true.lower), (cal.upper, true.upper), (cal.rig.image_size, true.rig.image_size)):
        if not torch.equal(a, b):
            raise ConfigError("the true plant must have the calibrated model's limits and image size")
    trained = run.learner
    uplant = UnitPlant(real, limiter=trained.limiter, normaliser=cal.normaliser)  # the network's units
    targets, paths = deployment_tasks(real, s.n_targets, s.n_path, s.seed)
    # the same network on the calibrated model itself, for reference (what simulation promises)
    ref_targets = dict(targets, u=cal.image(targets["theta"]))
    ref = deployment_metrics(trained, UnitPlant(cal, limiter=trained.limiter), ref_targets, {}, s.criterion,
                             s.max_fine, s.threshold_px, 30_000 + s.seed)
    log(f"on the calibrated model itself: 1 fine step {ref['fine1_px']:.2f} px, steps to 1 px "
        f"{ref['steps_1px_mean_capped']:.1f}")
    rows: Dict[str, List[Dict]] = {}
    trials = sorted(set(int(t) for t in s.trials))
    for mode in s.modes:
        eta = s.anchor_eta if mode == "anchor" else 0.0
        # its own copy of the trained state: online learning changes it
        learner = trained.with_options(online_anchor_eta=eta, online_anchor_sigma=s.anchor_sigma) \
            if hasattr(trained.options, "online_anchor_eta") else trained.with_options()
        state, done, rows[mode] = {}, 0, []
        for n in trials:
            online_trials(learner, uplant, n - done, s.criterion, state, s.seed)
            done = n
            if n == 0 and mode != s.modes[0]:  # nothing learnt yet: the first mode's row
                rows[mode].append(dict(rows[s.modes[0]][0]))
                continue
            r = deployment_metrics(learner, uplant, targets, paths, s.criterion, s.max_fine, s.threshold_px,
                                   30_000 + s.seed, s.tracking)
            if "seed_trials" in state:  # rendered: the share of (seed, trial)s whose adapt was undone
                r["trials_undone_share"] = state["undone"] / state["seed_trials"]
            rows[mode].append({"trials": n, **r})
            log(f"{mode} N={n}: coarse {r['coarse_px']:.1f} px, 1 fine {r['fine1_px']:.2f} px, steps to 1 px "
                f"{r['steps_1px_mean_capped']:.1f} ({100 * r['reach_1px_frac']:.0f} %), circle {r['circle_px']:.2f} px, "
                f"line {r['line_px']:.2f} px")
    ref_ibvs = None
    if s.ibvs:  # (e) the model-based reference, the same calibrated model, nothing learnt online
        from .learners import build_learner

        ibvs = build_learner("ibvs", 1, 1, cal.n_joints, cal.device, cal.dtype)
        ibvs.init_state([torch.Generator().manual_seed(s.seed)])
        ibvs.set_model(cal)
        ref_ibvs = deployment_metrics(ibvs, uplant, targets, paths, s.criterion, s.max_fine, s.threshold_px,
                                      30_000 + s.seed, s.tracking)
        log(f"ibvs on the calibrated model: 1 fine {ref_ibvs['fine1_px']:.2f} px, circle {ref_ibvs['circle_px']:.2f} px, "
            f"line {ref_ibvs['line_px']:.2f} px")
    out = {"settings": {**asdict(s), "trials": trials, "modes": list(s.modes)}, "command": command,
           "imperfection": imperfection, "calibration": calib, "train_seconds": run.train_seconds,
           "reference_calibrated": ref, "reference_ibvs": ref_ibvs, "rows": rows,
           "wall_seconds": time.perf_counter() - t_start}
    if s.real == "rendered":
        out["rendered"] = {"arm": s.arm, "led_offset_m": real.led_offset, "renders": real.scene.renders,
                           "render_seconds": real.scene.render_seconds, "renders_per_second": real.renders_per_second,
                           "looks": real.looks, "looks_unseen_share": real.unseen_share}
    return out


def rendered_plants(s: Settings, dtype=torch.float32):
    """real=rendered: (the nominal model: the arm's URDF with its LED link, the default rig; the
    rendered plant (vmc_torch.render.RenderedPlant), its cameras placed off the default rig by
    camera_shift_mm / camera_rot_deg as imperfect.make_true_plant draws them (plant_seed); that
    draw's record)."""
    from .render import RenderedPlant, arm_config, led_robot

    arm = arm_config(s.arm)
    nominal = Plant.from_config(led_robot(arm, arm["led_offset"]), StereoRig.default().to_config(), {}, dtype=dtype)
    placed = make_true_plant(nominal, link_mm=0.0, joint_offset_deg=0.0, camera_shift_mm=s.camera_shift_mm,
                             camera_rot_deg=s.camera_rot_deg, noise_px=0.0, round_px=False,
                             generator=torch.Generator().manual_seed(s.plant_seed))
    real = RenderedPlant.build(arm, placed.rig.to_config(), {}, dtype=dtype)
    return nominal, real, placed.imperfection


# ------------------------------------------------------------------------------------------ report
def fmt(v, nd=1):
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def verdict(v, target):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "not met"
    return ("met, and half of it" if v <= target / 2 else "met") if v <= target else "not met"


def report_markdown(result: Dict) -> str:
    """The REPORT.md section of a `sim2real` result (between BEGIN and END markers)."""
    args, calib, results, imp = SimpleNamespace(**result["settings"]), result["calibration"], result["rows"], result["imperfection"]
    cmd, train_sec, n_train_used, wall = result["command"], result["train_seconds"], args.n_train, result["wall_seconds"]
    results = {m: [(r["trials"], r) for r in rows] for m, rows in results.items()}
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
    if getattr(args, "real", "imperfect") == "rendered":
        L.append(f"| the arm, the sensor | pybullet's rendering of `{args.arm}` (vmc_torch.render): the URDF's links and "
                 "joint zeros, the LED's measured centroid (no added noise) | |")
    L += [f"| sensor | {imp['noise_px']:g} px Gaussian centroid noise, rounding {'on' if imp['round_px'] else 'off'} | |",
          "", f"Mean distance between true and nominal models over uniform joint draws: "
          f"{calib['gap_mm']:.1f} mm at the end effector, {calib['gap_px']:.1f} px in the images "
          f"(nominal model vs true plant, noise-free); calibrated model vs true plant: "
          f"{calib['gap_cal_px']:.1f} px.", "",
          "### Calibration (Tsai, vmc_torch.calibration.calibrate)", "",
          (f"{args.n_calib} LED positions per camera, pixels the LED's centroid in pybullet's images; world coordinates "
           "from **pybullet's link state of the LED** (= the URDF's FK to 1e-4 mm). "
           if getattr(args, "real", "imperfect") == "rendered" else
           f"{args.n_calib} LED positions per camera, pixels measured by the true cameras (noise as above); world "
           f"coordinates from the arm's **{'nominal model (what a lab has)' if args.calib_world == 'model' else 'true positions (exact external measurement)'}**. ")
          + "Reprojection errors are Euclidean per camera (px); held-out: 200 fresh positions of the same kind.", "",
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
          f"which starts from theta = 0); paths tracked in **{getattr(args, 'tracking', 'reach')}** mode"
          + (" (vmc_torch.tracking: one move and one fine move a point, joint probes every 4 points)"
             if getattr(args, "tracking", "reach") == "track" else " (a full reach per point)") + ". Online trials: one reach (coarse + 1 fine) to a random target (lazy arm, "
          "from where the last trial ended), then the online rule; counts are cumulative; evaluation itself does not learn.", "",
          "Online rules: **adapt** = `learner.adapt` only (the library's online learning, Eq. 26 on the chosen "
          "sub-cluster's Jacobian); **anchor** = `learner.adapt` with `online_anchor_eta` > 0 (the coarse "
          f"error of each trial shifts the image anchors v^j of similar sub-clusters around the winner, rate "
          f"{args.anchor_eta:g}, lattice width {args.anchor_sigma:g}; no extra robot move).", ""]
    head = ["| online trials | coarse px | 1 fine step px (median) | noise-free px | mm | steps to 1 px median / mean / capped | reach 1 px | circle px | line px |",
            "|---|---|---|---|---|---|---|---|---|"]

    def row(n, r):
        return (f"| {n} | {fmt(r['coarse_px'])} | {fmt(r['fine1_px'])} ({fmt(r['fine1_px_median'])}) | {fmt(r['fine1_clean_px'])} | "
                f"{fmt(r['fine1_mm'])} | {fmt(r['steps_1px_median'], 0)} / {fmt(r['steps_1px_mean'])} / {fmt(r['steps_1px_mean_capped'])} | "
                f"{100 * r['reach_1px_frac']:.0f} % | {fmt(r['circle_px'])} ({fmt(r['circle_px_from2'])}) | "
                f"{fmt(r['line_px'])} ({fmt(r['line_px_from2'])}) |")

    for mode, rows in results.items():
        L += [f"**{mode}**", ""] + head
        for n, r in rows:
            L.append(row(n, r))
        if rows and rows[0][1].get("circle_px_true") is not None:  # tracking mode: where the arm really is
            L += ["", "Noise-free px on the true arm (circle / line) and the largest joint step between points (rad), by "
                  "trial count: " + "; ".join(f"{n}: {fmt(r['circle_px_true'], 2)} / {fmt(r['line_px_true'], 2)} px, "
                                               f"{fmt(r['circle_max_joint_step_rad'], 3)} / {fmt(r['line_max_joint_step_rad'], 3)} rad"
                                               for n, r in rows) + "."]
        if rows and "targets_lost_share" in rows[0][1]:  # rendered: what occlusion dropped
            L += ["", "Occlusion (a look whose LED was not seen: dropped, never a number), by trial count: " + "; ".join(
                f"{n}: targets {100 * r['targets_lost_share']:.0f} %, circle points {100 * r['circle_points_dropped_share']:.0f} %, "
                f"line points {100 * r['line_points_dropped_share']:.0f} %"
                + (f", trials undone {100 * r['trials_undone_share']:.1f} %" if "trials_undone_share" in r else "")
                for n, r in rows) + "."]
        L.append("")
    ib = result.get("reference_ibvs")
    if ib:
        L += ["**ibvs**, the model-based reference on the same calibrated model (IK to the triangulated target, "
              "then Eq. (28) with the model's image Jacobian; nothing learnt online; paths a reach per point)", ""]
        L += head + [row("-", ib), ""]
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
          f"the cap as {args.max_fine} steps, and is judged met only if every target got there.", ""]
    ref = result["reference_calibrated"]
    L += [f"Reference, the same network on the calibrated model it was trained on (same targets, noise-free): "
          f"coarse {ref['coarse_px']:.1f} px, one fine step {ref['fine1_px']:.2f} px, fine steps to 1 px "
          f"{ref['steps_1px_mean_capped']:.1f} (capped mean), {100 * ref['reach_1px_frac']:.0f} % reach 1 px.", END, ""]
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
