"""Packages: vmc_torch and all its subpackages are found (nothing listed by hand that can drift);
conf/ and urdf/ live at the top level (design card) and ship inside the package as
vmc_torch.conf and vmc_torch.urdf, so an installed copy run from any directory finds them.
conf/'s config groups (one folder each) are listed as its subpackages: Python can import a
folder, and setuptools warns about every importable folder it is not told to ship.
Everything else is in pyproject.toml."""
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).parent
conf_groups = [f"vmc_torch.conf.{d.name}" for d in sorted((HERE / "conf").iterdir()) if d.is_dir()]
setup(packages=find_packages(include=["vmc_torch", "vmc_torch.*"]) + ["vmc_torch.conf", "vmc_torch.urdf"] + conf_groups,
      package_dir={"vmc_torch.conf": "conf", "vmc_torch.urdf": "urdf"})
