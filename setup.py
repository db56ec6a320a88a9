"""Maps the top-level folders onto the package names: common/ -> disastervc.common, services/ ->
disastervc.services. Everything else lives in pyproject.toml."""

from setuptools import find_packages, setup

packages = ["disastervc"]
for folder in ("common", "services"):
    packages.append(f"disastervc.{folder}")
    packages += [f"disastervc.{folder}.{name}" for name in find_packages(folder)]

setup(packages=packages)
