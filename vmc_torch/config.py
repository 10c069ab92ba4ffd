"""Structured-config schemas (typed Hydra overrides) and the one range-validation step.

Only the entry points read config; library functions take plain arguments.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from .errors import ConfigError


@dataclass
class RobotConf:
    urdf: str = "powercube.urdf"  # a path, or a file shipped in urdf/
    end_link: str = "tool"
    learned_joints: Optional[List[str]] = None  # default: joints 1-6 of a 7-joint arm, else all


@dataclass
class CameraConf:
    cameras: List[Any] = MISSING  # two camera entries, see vmc_torch.camera.TsaiCamera.from_config


@dataclass
class PlantConf:
    box_lo: List[float] = field(default_factory=lambda: [-0.3, 0.3, 0.0])  # m
    box_hi: List[float] = field(default_factory=lambda: [0.3, 0.8, 0.5])  # m
    noise_px: float = 0.0  # Gaussian centroid noise, px
    round_px: bool = False  # round measurements to whole pixels


@dataclass
class PlantApp:
    """`python -m vmc_torch.plant`: describe the arm and rig, measure the workspace fraction."""

    robot: RobotConf = field(default_factory=RobotConf)
    camera: CameraConf = field(default_factory=CameraConf)
    plant: PlantConf = field(default_factory=PlantConf)
    device: str = "cpu"
    dtype: str = "float32"
    seed: int = 0
    n_draws: int = 200_000


@dataclass
class ModelConf:
    """One schema for every learner (each reads the fields it needs); see conf/model/*.yaml."""

    name: str = "sc_paper"
    lattice: List[int] = field(default_factory=lambda: [7, 7, 7])
    schedule: str = "exponential"  # Eq. (16)
    eta_w: List[float] = field(default_factory=lambda: [1.0, 0.1])  # [init, final]
    eta_t: List[float] = field(default_factory=lambda: [0.5, 0.5])
    eta_a: List[float] = field(default_factory=lambda: [0.9, 0.9])
    sigma: List[float] = field(default_factory=lambda: [3.0, 1.5])
    limiter: bool = True  # hard limiter on every commanded joint vector
    a_init_scale: float = 0.1  # initial A ~ U(-a, a), normalised units
    # sub-clustering (sc_paper)
    K: float = 1.0  # §5.2
    sigma_sub: float = 0.1  # sigma_t of Eq. (22)
    capacity: int = 48  # initial bank size C (grown when needed)
    a_init: str = "nearest"  # a new sub-cluster's A: nearest | random
    # vmc_torch's own learner (sc): each departure from §4.2 behind its own flag
    anchor: bool = True  # Eq. (23) around the sub-cluster's own image anchor v^j
    jacobian: str = "rls"  # rls | eq26
    forget: float = 0.95  # RLS forgetting factor
    ridge: float = 1e-4  # RLS ridge (normalised px^2)
    explore: float = 0.02  # std of the joint perturbation on training fine moves (normalised)
    min_moves: int = 50  # test time: sub-clusters whose A has seen fewer moves do not compete
    backtracks: int = 3  # test time: halvings of a fine step that made the image error worse
    limit_aware: bool = True  # keep every output inside the joint limits by scaling steps
    broyden: bool = True  # test time: each reach refines its own copy of A from its moves (secant)
    anchor_radius: float = 0.05  # test time: only anchors within this of the nearest compete (normalised px; 0: off)
    online_anchor_eta: float = 0.5  # online learning: anchors learn the plant's bias from coarse errors (0: off)
    online_anchor_sigma: float = 1.5  # ... over the lattice neighbours, exp(-d^2 / sigma^2)
    max_cond_ratio: float = 2.0  # test time: only A with cond <= ratio x the neuron's best compete (0: off)
    probe: int = 3  # test time: a stalled reach measures the image Jacobian by joint probes, up to n times
    probe_step: float = 0.01  # ... each probe moves one joint this far (normalised)
    restarts: int = 0  # test time: then it moves to the criterion's next candidate, up to n times
    stall_ratio: float = 0.5  # stalled: a fine step kept more than this fraction of the image error
    stall_px: float = 0.3  # ... and left more than this (px); keep it above the sensor noise floor


@dataclass
class DataConf:
    n_train: int = 50_000  # §5.2


@dataclass
class EvalConf:
    n_test: int = 20_000  # §5.3.1
    fine_steps: int = 5  # fine movements after the coarse one, Eq. (28)
    report_step: int = 1  # the step results.json headlines (Table III: coarse + one fine)
    criteria: List[str] = field(default_factory=lambda: ["la", "ma", "mc"])
    seed: int = 12345  # test targets are the same for every training seed
    chunk: int = 8192  # targets x seeds per batch


@dataclass
class LogConf:
    every: int = 500  # steps between TensorBoard points
    tensorboard: bool = True
    figures: bool = True
    progress: bool = True


@dataclass
class TrainApp:
    """`python -m vmc_torch.train`: train, checkpoint, evaluate on isolated targets."""

    robot: RobotConf = field(default_factory=RobotConf)
    camera: CameraConf = field(default_factory=CameraConf)
    plant: PlantConf = field(default_factory=PlantConf)
    model: ModelConf = field(default_factory=ModelConf)
    data: DataConf = field(default_factory=DataConf)
    eval: EvalConf = field(default_factory=EvalConf)
    log: LogConf = field(default_factory=LogConf)
    n_seeds: int = 1
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 0  # torch CPU threads; 0 = auto: 1 for up to 2 seeds (small tensors), all cores for more
    workers: int = 0  # CPU: processes that each train a shard of the seeds in one pass; 0 = auto (one per core for > 2 seeds)


@dataclass
class TaskConf:
    name: str = "isolated"  # isolated | line | ellipse | csv
    path: Optional[str] = None  # task=csv: a CSV of x,y,z targets (m)
    n_points: Optional[int] = None  # line / ellipse: points along the path (600 / 628 in §5.3)
    space: str = "world"  # task=csv: world (x,y,z in m) | image (x1,y1,x2,y2 in px, §5.4.2)
    laps: int = 1  # trajectories: repeat the path this many times (a closed path: lap drift)


@dataclass
class TrackConf:
    """Trajectory tracking (vmc_torch.tracking.TrackOptions): mode=null is track for model=sc,
    reach (the paper's protocol) for the other learners."""

    mode: Optional[str] = None  # track | reach
    far_px: float = 5.0
    pull: float = 0.5
    pull_max_rad: float = 0.02
    step_max_rad: float = 0.1
    margin: float = 0.1
    start_room: float = 0.2
    start_fine_steps: int = 5
    probe_start: bool = True
    probe_every: int = 4  # J measured by joint probes every n points (0: Broyden only)
    jacobian: str = "path"  # path | network | probe
    reference: str = "start"  # start | network
    rehearse: bool = False


@dataclass
class ReachConf:
    """Test-time options of `model=sc` to change on a trained checkpoint (None: as trained)."""

    min_moves: Optional[int] = None
    anchor_radius: Optional[float] = None
    max_cond_ratio: Optional[float] = None
    backtracks: Optional[int] = None
    limit_aware: Optional[bool] = None
    broyden: Optional[bool] = None
    probe: Optional[int] = None
    probe_step: Optional[float] = None
    restarts: Optional[int] = None
    stall_ratio: Optional[float] = None
    stall_px: Optional[float] = None


@dataclass
class EvaluateApp:
    """`python -m vmc_torch.evaluate checkpoint=PATH task=...`."""

    checkpoint: str = MISSING
    task: TaskConf = field(default_factory=TaskConf)
    criterion: Optional[str] = None  # la | ma | mc; default: every criterion the run was evaluated with
    fine_steps: int = 5
    report_step: int = 1
    online: bool = False  # keep learning while solving (§5.3.2)
    neighbourhood: bool = True  # trajectories: Eqs. (32)-(33) over similar sub-clusters (§4.5)
    sigma: float = 1.0  # h_gamma spread of Eq. (33), lattice units
    limiter: Optional[bool] = None  # default: as trained
    reach: ReachConf = field(default_factory=ReachConf)  # sc's test-time options (default: as trained)
    tracking: TrackConf = field(default_factory=TrackConf)  # trajectories (vmc_torch.tracking)
    figures: bool = True  # trajectories: figures/ in the run directory
    n_test: int = 20_000
    seed: int = 12345
    chunk: int = 8192
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1  # torch CPU threads


def register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="plant_schema", node=PlantApp)
    cs.store(name="train_schema", node=TrainApp)
    cs.store(name="evaluate_schema", node=EvaluateApp)


def check_positive(name: str, value, minimum=1) -> None:
    if value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def validate_plant_app(cfg) -> None:
    check_positive("n_draws", cfg.n_draws)


def validate_train_app(cfg) -> None:
    """Range checks the types cannot express; one line naming the value."""
    check_positive("n_seeds", cfg.n_seeds)
    check_positive("data.n_train", cfg.data.n_train)
    check_positive("eval.n_test", cfg.eval.n_test)
    check_positive("eval.fine_steps", cfg.eval.fine_steps, minimum=0)
    check_positive("eval.report_step", cfg.eval.report_step, minimum=0)
    check_positive("eval.chunk", cfg.eval.chunk)
    check_positive("log.every", cfg.log.every)
    check_positive("threads", cfg.threads, minimum=0)  # 0: auto
    check_positive("workers", cfg.workers, minimum=0)  # 0: auto
    if cfg.seed < 0:
        raise ConfigError(f"seed must be >= 0, got {cfg.seed}")
    m = cfg.model
    if len(m.lattice) != 3 or any(s < 2 for s in m.lattice):
        raise ConfigError(f"model.lattice must be 3 sides each >= 2, got {list(m.lattice)}")
    if not m.K > 0:
        raise ConfigError(f"model.K must be > 0 (normalised joint distance), got {m.K}")
    check_positive("model.capacity", m.capacity)
    for name in ("eta_w", "eta_t", "eta_a", "sigma"):
        pair = list(getattr(m, name))
        if len(pair) != 2 or not all(v > 0 for v in pair):
            raise ConfigError(f"model.{name} must be [init, final] with both > 0, got {pair}")
    for c in cfg.eval.criteria:
        check_criterion(c)


TASKS = ("isolated", "line", "ellipse", "csv")


def check_criterion(name) -> None:
    from .criteria import CRITERIA

    if name not in CRITERIA:
        raise ConfigError(f"criterion {name!r} not supported. Available: {', '.join(CRITERIA)}")


def validate_evaluate_app(cfg) -> None:
    if cfg.task.name not in TASKS:
        raise ConfigError(f"task {cfg.task.name!r} not supported. Available: {', '.join(TASKS)}")
    if cfg.task.name == "csv" and not cfg.task.path:
        raise ConfigError("task=csv needs task.path=FILE.csv (columns x,y,z in metres)")
    if cfg.criterion is not None:
        check_criterion(cfg.criterion)
    check_positive("fine_steps", cfg.fine_steps, minimum=0)
    check_positive("report_step", cfg.report_step, minimum=0)
    check_positive("n_test", cfg.n_test)
    check_positive("chunk", cfg.chunk)
    check_positive("threads", cfg.threads)
    if cfg.task.n_points is not None:
        check_positive("task.n_points", cfg.task.n_points, minimum=2)
    if not cfg.sigma > 0:
        raise ConfigError(f"sigma must be > 0, got {cfg.sigma}")
    check_positive("task.laps", cfg.task.laps)
    if cfg.task.space not in ("world", "image"):
        raise ConfigError(f"task.space {cfg.task.space!r} not supported. Available: world, image")


register()


# ---------------------------------------------------------------------------------------------
# python -m vmc_torch.calibrate (conf/calibrate.yaml)
# ---------------------------------------------------------------------------------------------
@dataclass
class CalibrateApp:
    """`python -m vmc_torch.calibrate points=FILE.csv [check=FILE.csv]`: Tsai calibration of one
    camera; or `make_data=true`: write synthetic points files from the configured plant."""

    robot: RobotConf = field(default_factory=RobotConf)  # make_data only
    camera: CameraConf = field(default_factory=CameraConf)  # make_data only: the true rig
    points: Optional[str] = None  # CSV xw,yw,zw,xf,yf (m, px)
    check: Optional[str] = None  # held-out CSV, same columns
    name: Optional[str] = None  # camera name; default: the points file's stem
    width: int = 320  # px
    height: int = 240  # px
    dx: float = 0.01  # mm per sensor element
    dy: float = 0.01
    cx: Optional[float] = None  # px; image centre for the linear stage (default width / 2)
    cy: Optional[float] = None
    iters: int = 50  # Levenberg-Marquardt iterations
    make_data: bool = False
    n_points: int = 100  # make_data: training points per camera
    n_check: int = 100  # make_data: held-out points per camera (0: none)
    noise_px: float = 0.3  # make_data: Gaussian centroid noise, px
    round_px: bool = True  # make_data: round to whole pixels
    seed: int = 0
    out: Optional[str] = None  # make_data: output folder (default: the run directory)


def validate_calibrate_app(cfg) -> None:
    """Range checks for CalibrateApp; one line naming the value."""
    import math

    if not cfg.make_data and not cfg.points:
        raise ConfigError("calibrate needs points=FILE.csv (columns xw,yw,zw,xf,yf), or "
                          "make_data=true to write synthetic points files")
    check_positive("width", cfg.width)
    check_positive("height", cfg.height)
    for k in ("dx", "dy"):
        v = getattr(cfg, k)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{k} must be a finite number > 0 mm, got {v}")
    for k in ("cx", "cy"):
        v = getattr(cfg, k)
        if v is not None and not math.isfinite(v):
            raise ConfigError(f"{k} must be a finite number of px, got {v}")
    check_positive("iters", cfg.iters, minimum=0)
    if cfg.make_data:
        check_positive("n_points", cfg.n_points)
        check_positive("n_check", cfg.n_check, minimum=0)
        if not (math.isfinite(cfg.noise_px) and cfg.noise_px >= 0):
            raise ConfigError(f"noise_px must be a finite number >= 0 px, got {cfg.noise_px}")
    if cfg.seed < 0:
        raise ConfigError(f"seed must be >= 0, got {cfg.seed}")


ConfigStore.instance().store(name="calibrate_schema", node=CalibrateApp)
