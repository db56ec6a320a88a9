"""Checkpoint files: the folder is synced after the renames, and resuming falls back to the previous
checkpoint when the newest cannot be read."""

from __future__ import annotations

import os
import stat

import pytest

from disastervc.common.training.checkpoint import CheckpointError, load_latest_checkpoint, save_checkpoint


def test_the_folder_is_fsynced_after_a_checkpoint_is_renamed_into_it(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def recording_fsync(descriptor):
        synced.append(stat.S_ISDIR(os.fstat(descriptor).st_mode))
        return real_fsync(descriptor)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    save_checkpoint(tmp_path, 1, {"step": 1})
    assert synced == [False, True]  # the file's data, then the folder's entries


def test_resume_takes_the_previous_checkpoint_when_the_newest_is_unreadable(tmp_path, caplog):
    for update in (1, 2, 3):
        save_checkpoint(tmp_path, update, {"step": update})
    path, document = load_latest_checkpoint(tmp_path)
    assert path.name == "latest.pth" and document["step"] == 3
    for name in ("latest.pth", "update-000000003.pth"):  # a torn write: new bytes under the old names
        (tmp_path / f"{name}.torn").write_bytes(b"not a checkpoint")
        os.replace(tmp_path / f"{name}.torn", tmp_path / name)
    path, document = load_latest_checkpoint(tmp_path)
    assert path.name == "update-000000002.pth" and document["step"] == 2
    assert "latest.pth: not a checkpoint file" in caplog.text
    assert load_latest_checkpoint(tmp_path / "none") is None
    for name in ("update-000000002.pth", "update-000000001.pth"):
        (tmp_path / name).write_bytes(b"torn")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        load_latest_checkpoint(tmp_path)
