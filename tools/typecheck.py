"""mypy over our modules under their installed names: `python tools/typecheck.py [MYPY OPTION ...] [FILE ...]`.

pyproject.toml's package-dir installs common/ as disastervc.common and services/ as disastervc.services.
The editable install does that with an import hook, which mypy cannot follow: a plain `mypy common
services` names the files `common.*` and finds no module `disastervc.common.X`, so every import between
our own modules would be unresolved. This script checks every file of the package-dir table under the
name it is imported by, so those imports resolve to the files themselves. The options are the ones
pyproject.toml's [tool.mypy] sets; FILE arguments are checked beside the package.
"""

import os
import sys
import time
import tomllib
from pathlib import Path

from mypy import util
from mypy.fscache import FileSystemCache
from mypy.main import process_options, run_build
from mypy.modulefinder import BuildSource

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def package_dirs() -> dict[Path, str]:
    """Folder -> package name, from pyproject.toml's [tool.setuptools] package-dir."""
    with open(PROJECT_ROOT / "pyproject.toml", "rb") as config:
        mapping: dict[str, str] = tomllib.load(config)["tool"]["setuptools"]["package-dir"]
    return {(PROJECT_ROOT / folder).resolve(): package for package, folder in mapping.items()}


def installed_name(path: Path, packages: dict[Path, str]) -> str | None:
    """The module name `path` is imported by, or None for a file outside the package folders."""
    for folder in sorted(packages, key=lambda folder: len(folder.parts), reverse=True):
        if path.is_relative_to(folder):
            parts = [packages[folder], *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            return ".".join(parts)
    return None


def renamed(sources: list[BuildSource], packages: dict[Path, str]) -> list[BuildSource]:
    """The sources mypy found, each file of the package under the name it is installed by."""
    result = []
    for source in sources:
        name = installed_name(Path(source.path).resolve(), packages) if source.path else None
        if name is None:
            result.append(source)
        else:
            result.append(BuildSource(source.path, name, source.text, str(PROJECT_ROOT)))
    return result


def main(args: list[str]) -> int:
    started = time.time()
    packages = package_dirs()
    fscache = FileSystemCache()
    targets = [os.path.relpath(folder) for folder in packages]
    config = ["--config-file", str(PROJECT_ROOT / "pyproject.toml")]  # wherever it is run from
    sources, options = process_options([*config, *args, *targets], fscache=fscache)
    sources = renamed(sources, packages)
    _, messages, blockers = run_build(sources, options, fscache, started, sys.stdout, sys.stderr)
    formatter = util.FancyFormatter(sys.stdout, sys.stderr, options.hide_error_codes)
    n_errors, n_notes, n_files = util.count_stats(messages)
    if n_errors:
        print(formatter.format_error(n_errors, n_files, len(sources), blockers=blockers, use_color=False))
        return 2 if blockers else 1
    print(formatter.format_success(len(sources), use_color=False))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
