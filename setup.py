"""Packages: vmc_torch and all its subpackages are found (nothing listed by hand that can drift);
conf/ and urdf/ live at the top level (design card) and ship inside the package as
vmc_torch.conf and vmc_torch.urdf, so an installed copy run from any directory finds them.
Everything else is in pyproject.toml."""
from setuptools import find_packages, setup

setup(packages=find_packages(include=["vmc_torch", "vmc_torch.*"]) + ["vmc_torch.conf", "vmc_torch.urdf"],
      package_dir={"vmc_torch.conf": "conf", "vmc_torch.urdf": "urdf"})
