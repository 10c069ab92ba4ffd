"""Benchmark of the plant's fast paths against the reference implementations (not a test).

    python scripts/bench_plant.py [--device cpu] [--dtype float32] [--repeats 7] [--threads N] [--json OUT]

Side by side, in one process, same dtype and device:
  * `Plant.position` (fused forward kinematics) vs pytorch-kinematics
    `chain.forward_kinematics(robot.full_angles(theta))` end-effector position (results checked);
  * `plant.image` (FrozenRig fast path) vs `plant.rig.project(plant.position(theta))`
    (the differentiable StereoRig);
  * `plant.sample_workspace(50_000)` wall time and the acceptance fraction.
Each timing is the median of `--repeats` runs after warm-up; torch's default thread count unless
`--threads`. On a loaded machine (another process busy on a core) torch's OpenMP threads
oversubscribe and every elementwise op slows down many times: check `uptime` and compare
`--threads 1`.
Targets: position >= 10x at batch 100,000 and >= 3x at 64; sample_workspace(50k) <= 2 s.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

from vmc_torch.plant import Plant

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timeit(fn, device, repeats, min_time=0.02):
    """Median seconds per call of fn(); each repeat loops enough calls to last >= min_time."""
    for _ in range(2):  # warm-up
        fn()
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    once = max(time.perf_counter() - t0, 1e-7)
    inner = max(1, int(min_time / once))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        _sync(device)
        times.append((time.perf_counter() - t0) / inner)
    return statistics.median(times)


def fmt_s(s):
    if s >= 1:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{1e3 * s:.2f} ms"
    return f"{1e6 * s:.1f} us"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=sorted(DTYPES))
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 100_000])
    ap.add_argument("--n-sample", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch.set_num_threads (default: torch's default)")
    ap.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    device, dtype = torch.device(args.device), DTYPES[args.dtype]
    plant = Plant.default(device=device, dtype=dtype)
    robot = plant.robot
    g = torch.Generator(device=device).manual_seed(0)
    rows, results = [], {"device": str(device), "dtype": args.dtype, "threads": torch.get_num_threads(),
                         "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
                         "repeats": args.repeats, "cores": os.cpu_count(), "position": {}, "image": {}}

    with torch.no_grad():
        for B in args.batches:
            theta = plant.sample_joints(B, g)

            def ours():
                return plant.position(theta)

            def pk_ref():
                return robot.chain.forward_kinematics(robot.full_angles(theta)).get_matrix()[:, :3, 3]

            err = (ours() - pk_ref()).abs().max().item()
            tol = 1e-5 if dtype == torch.float32 else 1e-12
            if not err < tol:
                sys.exit(f"error: fused position differs from pytorch-kinematics by {err:g} m at batch {B}")
            t_ours, t_pk = timeit(ours, device, args.repeats), timeit(pk_ref, device, args.repeats)
            target = 10.0 if B >= 100_000 else 3.0 if B <= 64 else None
            speedup = t_pk / t_ours
            results["position"][str(B)] = {"fused_s": t_ours, "pytorch_kinematics_s": t_pk,
                                           "speedup": speedup, "max_abs_diff_m": err,
                                           "target_speedup": target}
            ok = "" if target is None else (" (target >= %gx: %s)" % (target, "met" if speedup >= target else "MISSED"))
            rows.append((f"position, batch {B:,}", "Plant.position (fused FK)", fmt_s(t_ours),
                         "pk chain.forward_kinematics", fmt_s(t_pk), f"{speedup:.1f}x{ok}"))

        for B in args.batches:
            theta = plant.sample_joints(B, g)

            def fast():
                return plant.image(theta)

            def slow():
                return plant.rig.project(plant.position(theta))

            err = (fast() - slow()).abs().max().item()
            t_fast, t_slow = timeit(fast, device, args.repeats), timeit(slow, device, args.repeats)
            results["image"][str(B)] = {"fast_s": t_fast, "rig_s": t_slow, "speedup": t_slow / t_fast,
                                        "max_abs_diff_px": err}
            rows.append((f"image, batch {B:,}", "plant.image (FrozenRig)", fmt_s(t_fast),
                         "rig.project(position)", fmt_s(t_slow), f"{t_slow / t_fast:.1f}x"))

        n = args.n_sample
        plant.sample_workspace(min(n, 1000), generator=g)  # warm-up

        def sample():
            return plant.sample_workspace(n, generator=g)

        times = []
        for _ in range(max(3, args.repeats // 2)):
            _sync(device)
            t0 = time.perf_counter()
            sample()
            _sync(device)
            times.append(time.perf_counter() - t0)
        t_sample = statistics.median(times)
        fraction = plant.workspace_fraction(1_000_000, generator=g)
        results["sample_workspace"] = {"n": n, "seconds": t_sample, "target_s": 2.0,
                                       "acceptance_fraction": fraction}
        rows.append((f"sample_workspace({n:,})", "", fmt_s(t_sample), "", "",
                     f"target <= 2 s: {'met' if t_sample <= 2.0 else 'MISSED'}; "
                     f"acceptance {100 * fraction:.2f} % (of 1e6 draws)"))

    load = ""
    try:
        load = ", load average %.2f" % os.getloadavg()[0]
    except (AttributeError, OSError):
        pass
    print(f"plant benchmark: {device} {args.dtype}, {torch.get_num_threads()} threads of {os.cpu_count()} cores"
          f"{load}, torch {torch.__version__}, median of {args.repeats}")
    print()
    print("| case | ours | time | reference | time | speed-up / note |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
