"""Maps the top-level folders onto the package names: common/ -> disastervc.common, services/ ->
disastervc.services. Everything else lives in pyproject.toml."""

from setuptools import find_packages, setup

DATA_FOLDERS = ("common.sim.scenes", "common.experiments.data")
"""Folders of data files (no __init__.py), installed as packages so that setuptools ships them
(pyproject.toml's package-data names their files) instead of warning that they would be ignored."""

packages = ["disastervc"]
for folder in ("common", "services"):
    packages.append(f"disastervc.{folder}")
    packages += [f"disastervc.{folder}.{name}" for name in find_packages(folder)]
packages += [f"disastervc.{folder}" for folder in DATA_FOLDERS]

setup(packages=packages)
