"""Structured-config schemas (typed Hydra overrides) and the one range-validation step.

Only the entry points read config; library functions take plain arguments.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any, Dict, List, Optional, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from .errors import ConfigError


@dataclass
class RobotConf:
    urdf: str = "powercube.urdf"  # a path, or a file shipped in urdf/
    end_link: str = "tool"  # the chain's last link (the end effector)
    learned_joints: Optional[List[str]] = None  # default: joints 1-6 of a 7-joint arm, else all


@dataclass
class CameraConf:
    cameras: List[Any] = MISSING  # two camera entries, see vmc_torch.camera.TsaiCamera.from_config


def render_schema() -> type:
    """The rendered plant's options (vmc_torch.render.DEFAULTS: LED radius, fill share for
    visibility, control kinematic | position, gravity, gains, settle steps)."""
    from .render import DEFAULTS

    return make_dataclass("RenderConf", [(k, type(v), field(default=v)) for k, v in DEFAULTS.items()])


RenderConf = render_schema()
PLANT_KINDS = ("analytic", "rendered")


@dataclass
class PlantConf:
    box_lo: List[float] = field(default_factory=lambda: [-0.3, 0.3, 0.0])  # m
    box_hi: List[float] = field(default_factory=lambda: [0.3, 0.8, 0.5])  # m
    noise_px: float = 0.0  # Gaussian centroid noise, px
    round_px: bool = False  # round measurements to whole pixels
    led_offset: Optional[List[float]] = None  # m, end link frame: the end point is an LED there (vmc_torch.render)
    kind: str = "analytic"  # analytic (FK + Tsai) | rendered (pybullet renders, the LED found in the images)
    render: Any = field(default_factory=lambda: RenderConf())  # kind=rendered: vmc_torch.render.DEFAULTS


@dataclass
class PlantApp:
    """`python -m vmc_torch.plant`: describe the arm and rig, measure the workspace fraction."""

    robot: RobotConf = field(default_factory=RobotConf)
    camera: CameraConf = field(default_factory=CameraConf)
    plant: PlantConf = field(default_factory=PlantConf)
    device: str = "cpu"  # cpu | cuda
    dtype: str = "float32"  # float32 | float64
    seed: int = 0  # the workspace sampler's seed
    n_draws: int = 200_000  # uniform joint draws that measure the workspace fraction


def model_schemas() -> Dict[str, type]:
    """The `model` config group's schema for each learner: its own Options dataclass (fields,
    defaults, types) plus `name`, so conf/model/<name>.yaml holds only what differs and an
    unknown key or a value of the wrong type is refused by Hydra."""
    from .learners import LEARNERS

    return {name: make_dataclass(f"{name}_model", [("name", str, field(default=name))], bases=(cls.Options,))
            for name, cls in LEARNERS.items()}


def reach_schema() -> type:
    """evaluate's `reach.<option>`: every learner's test-time options (None: as trained)."""
    from .learners import LEARNERS

    found = {}
    for cls in LEARNERS.values():
        hints = get_type_hints(cls.Options)
        for name in cls.test_time_options():
            found.setdefault(name, hints[name])
    return make_dataclass("ReachConf", [(k, Optional[t], field(default=None)) for k, t in found.items()])


ReachConf = reach_schema()


@dataclass
class DataConf:
    n_train: int = 50_000  # §5.2


@dataclass
class EvalConf:
    n_test: int = 20_000  # §5.3.1
    fine_steps: int = 5  # fine movements after the coarse one, Eq. (28)
    report_step: int = 1  # the step results.json headlines (Table III: coarse + one fine)
    criteria: List[str] = field(default_factory=lambda: ["la", "ma", "mc"])  # redundancy criteria: la (Eq. 29) | ma (Eq. 30) | mc (Eq. 31)
    seed: int = 12345  # test targets are the same for every training seed
    chunk: int = 8192  # targets x seeds per batch
    compile: str = "false"  # each chunk's reach through torch.compile: true | false | auto (= false: a graph per criterion and chunk shape, minutes each on a CPU with a cold cache; docs/performance.md)


@dataclass
class LogConf:
    every: int = 500  # steps between TensorBoard points
    tensorboard: bool = True  # TensorBoard events under tb/seed_<k>/
    figures: bool = True  # figures in TensorBoard and figures/
    progress: bool = True  # a progress bar while training


@dataclass
class CheckpointConf:
    """Training-state checkpoints (vmc_torch.resume), besides the one at an interrupt."""

    every_steps: int = 0  # at every multiple of this step (a multiple of log.every; 0: none)
    every_minutes: float = 5.0  # at the first log point this long after the last (0: none)


@dataclass
class TrainApp:
    """`python -m vmc_torch.train`: train, checkpoint, evaluate on isolated targets."""

    robot: RobotConf = field(default_factory=RobotConf)
    camera: CameraConf = field(default_factory=CameraConf)
    plant: PlantConf = field(default_factory=PlantConf)
    model: Any = MISSING  # a conf/model/ group option (each learner's own schema)
    data: DataConf = field(default_factory=DataConf)
    eval: EvalConf = field(default_factory=EvalConf)
    log: LogConf = field(default_factory=LogConf)
    n_seeds: int = 1  # networks trained, seeds seed .. seed + n_seeds - 1
    seed: int = 0  # the first seed (initial conditions and data streams)
    device: str = "cpu"  # cpu | cuda
    dtype: str = "float32"  # float32 | float64
    threads: int = 0  # torch CPU threads; 0 = auto: 1 for up to 2 seeds (small tensors), all cores for more
    compile: str = "auto"  # the training step through torch.compile: true | false | auto (where inductor's cache holds the job, or a run long enough to repay compiling; docs/performance.md)
    seeds_per_batch: int = 0  # seeds trained in one pass (the partition, so every network, depends on this and n_seeds only); 0 = 10; a GPU: all
    workers: int = 0  # CPU: processes that run batches of seeds at once (no effect on any number); 0 = auto (one per core)
    steps_per_call: int = 0  # compiled training steps per call of one graph (a learner that does not look ahead); 0 = 1
    checkpoint: CheckpointConf = field(default_factory=CheckpointConf)
    resume: Optional[str] = None  # an interrupted run's directory: continue it there (same overrides)


@dataclass
class TaskConf:
    name: str = "isolated"  # isolated | line | ellipse | csv
    path: Optional[str] = None  # task=csv: a CSV of x,y,z targets (m)
    n_points: Optional[int] = None  # line / ellipse: points along the path (600 / 628 in §5.3)
    space: str = "world"  # task=csv: world (x,y,z in m) | image (x1,y1,x2,y2 in px, §5.4.2)
    laps: int = 1  # trajectories: repeat the path this many times (a closed path: lap drift)


def track_schema() -> type:
    """evaluate's `tracking.<option>`: vmc_torch.tracking.TrackOptions' fields (None: its default;
    mode None: track for model=sc, reach, the paper's protocol, for the other learners)."""
    from .tracking import TrackOptions

    hints = get_type_hints(TrackOptions)
    return make_dataclass("TrackConf", [(f.name, Optional[hints[f.name]], field(default=None))
                                        for f in fields(TrackOptions) if f.name not in ("neighbourhood", "sigma")])


TrackConf = track_schema()


def imperfect_schema() -> type:
    """deploy=imperfect: the seeded lab-sized errors of vmc_torch.imperfect.make_true_plant, its
    DEFAULTS (link_mm, joint_offset_deg, camera_shift_mm, camera_rot_deg, noise_px, round_px),
    and the seed of their signs."""
    from .imperfect import DEFAULTS

    return make_dataclass("ImperfectConf", [(k, type(v), field(default=v)) for k, v in DEFAULTS.items()]
                          + [("seed", int, field(default=1234))])


ImperfectConf = imperfect_schema()


@dataclass
class EvaluateApp:
    """`python -m vmc_torch.evaluate checkpoint=PATH task=...`."""

    checkpoint: str = MISSING  # a training run's checkpoint.safetensors
    task: TaskConf = field(default_factory=TaskConf)
    criterion: Optional[str] = None  # la | ma | mc; default: every criterion the run was evaluated with
    fine_steps: int = 5  # fine movements after the coarse one, Eq. (28)
    report_step: int = 1  # the step results.json headlines (Table III: coarse + one fine)
    online: bool = False  # keep learning while solving (§5.3.2)
    neighbourhood: bool = True  # trajectories: Eqs. (32)-(33) over similar sub-clusters (§4.5)
    sigma: float = 1.0  # h_gamma spread of Eq. (33), lattice units
    limiter: Optional[bool] = None  # default: as trained
    reach: ReachConf = field(default_factory=ReachConf)  # the learner's test-time options (None: as trained)
    tracking: TrackConf = field(default_factory=TrackConf)  # trajectories (vmc_torch.tracking)
    figures: bool = True  # trajectories: figures/ in the run directory
    n_test: int = 20_000  # isolated targets
    seed: int = 12345  # test targets' seed (the same targets for every network)
    chunk: int = 8192  # targets x seeds per batch
    device: str = "cpu"  # cpu | cuda
    dtype: str = "float32"  # float32 | float64
    threads: int = 1  # torch CPU threads
    seeds_per_batch: int = 0  # isolated task: seeds that reach in one pass (as training's); 0 = 10; a GPU: all
    workers: int = 0  # isolated task on a CPU: processes that run batches of seeds at once (no effect on any number); 0 = auto
    compile: str = "false"  # isolated task: each chunk's reach through torch.compile: true | false | auto (= false; docs/performance.md)
    deploy: str = "none"  # none: the plant it was trained on | imperfect: a seeded true plant with lab errors | rendered: pybullet renders it (vmc_torch.render)
    imperfect: ImperfectConf = field(default_factory=ImperfectConf)
    render: RenderConf = field(default_factory=RenderConf)  # deploy=rendered


DEPLOY = ("none", "imperfect", "rendered")


def register() -> None:
    # conf/train.yaml's run dir: `resume` where given, else the usual dated folder (oc.select
    # would take resume's value, None, since the key exists)
    OmegaConf.register_new_resolver("vmc_or", lambda value, default: value if value else default, replace=True)
    cs = ConfigStore.instance()
    for name, node in model_schemas().items():
        cs.store(group="model", name=f"{name}_schema", node=node)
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
    check_positive("seeds_per_batch", cfg.seeds_per_batch, minimum=0)  # 0: the default
    check_checkpoint(cfg.checkpoint, cfg.log.every)
    if cfg.seed < 0:
        raise ConfigError(f"seed must be >= 0, got {cfg.seed}")
    if cfg.plant.kind not in PLANT_KINDS:
        raise ConfigError(f"plant.kind {cfg.plant.kind!r} not supported. Available: {', '.join(PLANT_KINDS)}")
    from .learners.compiled import check_steps_per_call, compile_setting

    compile_setting(cfg.compile)  # true | false | auto, one line otherwise
    check_steps_per_call(cfg.steps_per_call)
    eval_compile(cfg.eval.compile, "eval.compile")
    from .learners import get_learner
    from .learners.base import make_options

    model = OmegaConf.to_container(cfg.model, resolve=True)
    name = model.pop("name")
    make_options(get_learner(name).Options, model, name)  # range checks, one line
    for c in cfg.eval.criteria:
        check_criterion(c)


def check_checkpoint(ck, log_every: int) -> None:
    """checkpoint.every_steps: >= 0 and a multiple of log.every (a checkpoint at a log point keeps
    the TensorBoard curve of a resumed run the same); checkpoint.every_minutes: finite, >= 0."""
    import math

    check_positive("checkpoint.every_steps", ck.every_steps, minimum=0)
    if ck.every_steps % log_every:
        raise ConfigError(f"checkpoint.every_steps must be a multiple of log.every ({log_every}), got {ck.every_steps}")
    if not (math.isfinite(ck.every_minutes) and ck.every_minutes >= 0):
        raise ConfigError(f"checkpoint.every_minutes must be a finite number >= 0, got {ck.every_minutes}")


def eval_compile(value, name: str) -> bool:
    """An evaluation's compile option as a bool: true | false | auto; auto is false (compiling the
    reach costs minutes a graph on a CPU with a cold cache, more than a 20-seed evaluation takes:
    docs/performance.md; no GPU was measured).  Anything else: one line naming the value."""
    from .learners.compiled import compile_setting

    return compile_setting(value, name) == "true"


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
    check_positive("workers", cfg.workers, minimum=0)  # 0: auto
    check_positive("seeds_per_batch", cfg.seeds_per_batch, minimum=0)  # 0: the default
    eval_compile(cfg.compile, "compile")
    if cfg.task.n_points is not None:
        check_positive("task.n_points", cfg.task.n_points, minimum=2)
    if not cfg.sigma > 0:
        raise ConfigError(f"sigma must be > 0, got {cfg.sigma}")
    check_positive("task.laps", cfg.task.laps)
    if cfg.task.space not in ("world", "image"):
        raise ConfigError(f"task.space {cfg.task.space!r} not supported. Available: world, image")
    if cfg.deploy not in DEPLOY:
        raise ConfigError(f"deploy {cfg.deploy!r} not supported. Available: {', '.join(DEPLOY)}")
    from .imperfect import DEFAULTS, check_magnitude

    for k, v in DEFAULTS.items():
        if not isinstance(v, bool):  # the magnitudes (round_px is a switch)
            check_magnitude(f"imperfect.{k}", getattr(cfg.imperfect, k))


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
    dy: float = 0.01  # mm per sensor element (rows)
    cx: Optional[float] = None  # px; image centre for the linear stage (default width / 2)
    cy: Optional[float] = None  # px (default height / 2)
    iters: int = 50  # Levenberg-Marquardt iterations
    make_data: bool = False  # write synthetic points files from the configured plant instead of calibrating
    n_points: int = 100  # make_data: training points per camera
    n_check: int = 100  # make_data: held-out points per camera (0: none)
    noise_px: float = 0.3  # make_data: Gaussian centroid noise, px
    round_px: bool = True  # make_data: round to whole pixels
    rendered: bool = False  # make_data: detections in pybullet's images (vmc_torch.render) instead of projections
    led_offset: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.03])  # make_data rendered: the LED (m, end link frame)
    seed: int = 0  # make_data: the configurations' and the noise's seed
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
