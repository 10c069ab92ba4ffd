"""Write `urdf/powercube.urdf` from the paper's D-H table and limits (vmc_torch.dh).

    python scripts/make_urdf.py [--out urdf/powercube.urdf]
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from vmc_torch.dh import DH_TABLE, LIMITS_DEG, make_urdf


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="urdf/powercube.urdf", help="output URDF path")
    out = Path(p.parse_args(argv).out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(make_urdf(DH_TABLE, LIMITS_DEG), encoding="utf-8")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
