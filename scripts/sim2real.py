"""Sim-to-real (paper §5.2, §5.4): train offline on a calibrated model, deploy on the "true" arm.

    python scripts/sim2real.py --n-train 50000 --seed 0 --trials 0,20,100,500 --out results/
    python scripts/sim2real.py --real rendered --modes adapt --trials 0,500 --report rendered_sim2real.md \
        --json results/rendered_sim2real.json --out results/   # the true plant rendered by pybullet

The work is vmc_torch.sim2real.sim2real (see its docstring); this is the command line. A Markdown
section is written into OUT/REPORT.md (replacing an earlier one from this script).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields
from pathlib import Path

import torch

from vmc_torch.checkpoint import write_atomic
from vmc_torch.errors import VmcError
from vmc_torch.sim2real import Settings, report_markdown, sim2real, write_report


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = Settings()
    for f in fields(Settings):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(d, f.name)
        if f.name in ("trials", "modes"):
            p.add_argument(flag, default=",".join(map(str, value)), help=f"comma-separated (default {','.join(map(str, value))})")
        elif isinstance(value, bool):
            p.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_false",
                           help=f"turn {f.name} off")
        else:
            p.add_argument(flag, type=type(value), default=value, help=f"default {value}")
    p.add_argument("--out", default="results/")
    p.add_argument("--report", default="REPORT.md", help="Markdown file (under --out) to write the section into")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    log = lambda s: print(f"[{time.perf_counter() - t0:6.0f} s] {s}", flush=True)
    values = {f.name: getattr(args, f.name) for f in fields(Settings)}
    try:
        values["trials"] = [int(t) for t in args.trials.split(",") if t.strip()]
        values["modes"] = [m for m in args.modes.split(",") if m.strip()]
    except ValueError:
        raise SystemExit(f"error: --trials must be comma-separated integers, got {args.trials!r}")
    cmd = "python scripts/sim2real.py " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        result = sim2real(Settings(**values), dtype=getattr(torch, args.dtype), log=log, command=cmd)
    except VmcError as err:
        raise SystemExit(f"error: {err}")
    section = report_markdown(result)
    write_report(Path(args.out) / args.report, section)
    if args.json:
        write_atomic(args.json, json.dumps(result, indent=2, default=float))
    print(section)


if __name__ == "__main__":
    main()
