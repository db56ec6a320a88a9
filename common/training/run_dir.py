"""One run per run directory: a new run refuses a folder that already holds one, unless told to
continue it (``--resume``) or to replace it (``--overwrite``).

A reused folder used to mix runs: the final evaluation read another run's newer checkpoint, the
checkpoint cleanup deleted the new run's files, and TensorBoard overlaid every run's events.
"""

from __future__ import annotations

import shutil
from pathlib import Path

EPISODES_DIR = "episodes"
"""RUN_DIR/episodes/actorN.jsonl: each local actor's episode log (``dvc-actor --episode-log``), one line per
finished episode; a remote actor's stays on its host (its metrics still carry the newest episode)."""
RUN_FILES = ("config.json", "checkpoints", "tb", "logs", "metrics", "timeline.jsonl", "summary.json",
             "prometheus_targets.json", "processes.json", "process-config", "chaos.md", "weights.key", EPISODES_DIR)
"""What a run writes into its directory; ``--overwrite`` removes these and nothing else."""


class RunDirError(ValueError):
    """The run directory cannot be used as asked; the message says what to pass instead."""


def claim_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> Path:
    """Check that ``run_dir`` can take this run and make it: a new run needs an empty or missing
    folder (``overwrite`` first removes a previous run's files), ``resume`` needs its latest.pth."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"--run-dir {run_dir} is a file, not a directory: give a folder path")
    if resume and overwrite:
        raise RunDirError("--resume continues the run in --run-dir and --overwrite deletes it: pass one of them")
    if resume:
        if not (run_dir / "checkpoints" / "latest.pth").is_file():
            raise RunDirError(f"--resume: no checkpoints/latest.pth in {run_dir}: "
                              f"drop --resume to start a new run there")
        return run_dir
    if overwrite:
        for name in RUN_FILES:
            path = run_dir / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
    held = sorted(entry.name for entry in run_dir.iterdir()) if run_dir.is_dir() else []
    if held:
        shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
        hint = ("it holds files no run writes; remove them or choose another --run-dir" if overwrite else
                "pass --resume to continue that run, --overwrite to replace it, or choose another --run-dir")
        raise RunDirError(f"--run-dir {run_dir} is not empty ({shown}): {hint}")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirError(f"--run-dir {run_dir}: cannot create it ({exc.strerror or exc})") from None
    return run_dir
