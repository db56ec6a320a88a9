"""Checkpoints: written to a temporary file and renamed, loaded with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only (no pickled objects), so
loading it cannot run code. An interrupted write leaves the previous checkpoint in place.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from disastervc.common.algos.learner import Learner

log = logging.getLogger(__name__)

FILE_FORMAT = "disastervc-checkpoint/1"
"""The ``format`` of a checkpoint file's envelope; the learner state inside carries its own
(:data:`disastervc.common.algos.learner.CHECKPOINT_FORMAT`)."""
_NAME = re.compile(r"^update-(\d{9})\.pth$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or not one of ours; the message names the file."""


def save_checkpoint(folder: Path, updates: int, payload: dict[str, Any], keep: int = 3) -> Path:
    """Write ``payload`` as ``folder/update-NNNNNNNNN.pth`` atomically, point ``folder/latest.pth`` at it
    (a copy-free hard link where possible) and keep the newest ``keep`` numbered files up to this one.
    A file numbered above ``updates`` is not this run's, so cleanup leaves it alone."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"update-{updates:09d}.pth"
    document = {"format": FILE_FORMAT, **payload}
    with tempfile.NamedTemporaryFile(dir=folder, prefix=".tmp-", suffix=".pth", delete=False) as handle:
        temporary = Path(handle.name)
    try:
        torch.save(document, temporary)
        with open(temporary, "rb") as stream:
            os.fsync(stream.fileno())
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    _link_latest(folder, target)
    _fsync_folder(folder)  # the renames themselves survive a power cut only once the folder is synced
    for old in sorted(p for p in folder.iterdir() if p.name <= target.name and _NAME.match(p.name))[:-keep]:
        old.unlink(missing_ok=True)
    return target


def _link_latest(folder: Path, target: Path) -> None:
    latest_tmp = folder / ".latest.tmp"
    latest_tmp.unlink(missing_ok=True)
    try:
        os.link(target, latest_tmp)
    except OSError:
        latest_tmp.write_bytes(target.read_bytes())
    os.replace(latest_tmp, folder / "latest.pth")


def _fsync_folder(folder: Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def load_latest_checkpoint(folder: Path, map_location: str | torch.device = "cpu"
                           ) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint in ``folder``: ``latest.pth``, or where that is unreadable (a
    torn disk, a bad copy) the numbered files from the newest down, each refusal logged. None when the
    folder holds no checkpoint; CheckpointError when it holds only unreadable ones."""
    latest = latest_checkpoint(folder)
    numbered = sorted((p for p in folder.iterdir() if _NAME.match(p.name)), reverse=True) if folder.is_dir() else []
    candidates = ([latest] if latest is not None else []) + numbered
    if not candidates:
        return None
    errors = []
    for path in candidates:
        try:
            return path, load_checkpoint(path, map_location=map_location)
        except CheckpointError as exc:
            log.warning("%s; trying the previous checkpoint", exc)
            errors.append(str(exc))
    raise CheckpointError(f"no readable checkpoint in {folder}: {'; '.join(errors)}")


def load_resume_checkpoint(folder: Path, algo: dict[str, Any], map_location: str | torch.device = "cpu"
                           ) -> tuple[Path, dict[str, Any]] | None:
    """What a ``--resume`` continues from, for ``dvc-train`` and the learner service alike: the newest
    readable checkpoint in ``folder`` (:func:`load_latest_checkpoint`; None when there is none), under
    the one compatibility rule: it was written with the same algorithm config (``algo``, an
    ``AlgoConfig.to_dict()``), else CheckpointError naming the settings that differ."""
    found = load_latest_checkpoint(folder, map_location=map_location)
    if found is None:
        return None
    path, document = found
    stored = document.get("algo")
    if stored != algo:
        if not isinstance(stored, dict):
            raise CheckpointError(f"--resume: {path} does not say which algorithm config wrote it")
        differ = sorted(k for k in set(stored) | set(algo) if stored.get(k) != algo.get(k))
        shown = ", ".join(f"{k} {stored.get(k)!r} there, {algo.get(k)!r} now" for k in differ[:6])
        raise CheckpointError(f"--resume: {path} was trained with a different algorithm config ({shown}"
                              f"{', ...' if len(differ) > 6 else ''}): resume with the settings it was "
                              "trained with, or start a new run")
    return path, document


@dataclass(frozen=True)
class Resumed:
    """Where a resumed run continues: the checkpoint it read and the run's counters at that point."""

    path: Path
    env_steps: int
    episodes: int
    fresh_transitions: int
    """Transitions of first uses trained on (the learner service's lr_schedule progress); 0 if not kept."""


def save_training_checkpoint(folder: Path, learner: Learner, *, env_steps: int, episodes: int, scene: str,
                             **extra: Any) -> Path:
    """The one checkpoint layout of both trainers (the serial trainer and the learner service): the
    algorithm config (what :func:`load_resume_checkpoint` compares), the learner's state, the run's
    counters and ``extra`` (plain values only), numbered by the learner's updates."""
    payload = {"algo": learner.config.to_dict(), "learner": learner.state_dict(), "env_steps": env_steps,
               "episodes": episodes, "scene": scene, **extra}
    return save_checkpoint(folder, learner.updates, payload)


def resume_training(folder: Path, learner: Learner, map_location: str | torch.device = "cpu") -> Resumed | None:
    """Load into ``learner`` the newest checkpoint in ``folder`` that its config may continue
    (:func:`load_resume_checkpoint`); None when there is none."""
    found = load_resume_checkpoint(folder, learner.config.to_dict(), map_location=map_location)
    if found is None:
        return None
    path, document = found
    learner.load_state_dict(document["learner"])
    return Resumed(path=path, env_steps=int(document.get("env_steps", 0)), episodes=int(document.get("episodes", 0)),
                   fresh_transitions=int(document.get("fresh_transitions", 0)))


def latest_checkpoint(folder: Path) -> Path | None:
    """``folder/latest.pth``, the checkpoint this run wrote last, or None. Not the highest-numbered
    file: a folder that held an earlier, longer run would give that run's."""
    latest = folder / "latest.pth"
    return latest if latest.is_file() else None


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and check a checkpoint; any problem is a CheckpointError naming the file."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    if not zipfile.is_zipfile(path):  # torch.save's format; a text or other file fails inside torch oddly
        raise CheckpointError(f"checkpoint {path}: not a checkpoint file; pass one a run wrote, "
                              f"such as RUN_DIR/checkpoints/latest.pth")
    try:
        document = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"checkpoint {path}: cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(document, dict) or document.get("format") != FILE_FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a DisasterVC checkpoint "
                              f"(format {document.get('format') if isinstance(document, dict) else None!r})")
    return document
