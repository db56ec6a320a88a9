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


def test_resume_takes_only_a_checkpoint_of_the_same_algorithm_config(tmp_path):
    from disastervc.common.algos.config import make_algo_config
    from disastervc.common.training.checkpoint import load_resume_checkpoint

    trained = make_algo_config("drl-disastervc").to_dict()
    assert load_resume_checkpoint(tmp_path, trained) is None  # nothing to resume: the caller decides
    save_checkpoint(tmp_path, 3, {"algo": trained, "step": 3})
    path, document = load_resume_checkpoint(tmp_path, trained)
    assert document["step"] == 3 and path.name == "latest.pth"
    other = make_algo_config("drl-disastervc", heads=8, use_pc=False).to_dict()
    with pytest.raises(CheckpointError, match=r"different algorithm config \(heads 4 there, 8 now, use_pc True"):
        load_resume_checkpoint(tmp_path, other)
    save_checkpoint(tmp_path, 4, {"step": 4})  # written without its config
    with pytest.raises(CheckpointError, match="does not say which algorithm config"):
        load_resume_checkpoint(tmp_path, trained)


def test_both_trainers_save_and_resume_through_one_layout(tmp_path):
    """save_training_checkpoint / resume_training: what the serial trainer and the learner service
    write and read back, under the one rule that the algorithm config must be the same."""
    from disastervc.common.algos.config import make_algo_config
    from disastervc.common.algos.learner import Learner
    from disastervc.common.sim.scene import load_scene
    from disastervc.common.sim.spec import EnvSpec
    from disastervc.common.training.checkpoint import resume_training, save_training_checkpoint

    scene = load_scene("tiny")
    env = EnvSpec.of(scene, scene.sim_params())
    algo = make_algo_config("impala", conv_channels=(4, 8), fc_width=16)
    learner = Learner(algo, env.obs_shape, env.n_uvs, env.action_dims)
    learner.updates = 7
    path = save_training_checkpoint(tmp_path, learner, env_steps=1200, episodes=5, scene="tiny",
                                    fresh_transitions=900)
    assert path.name == "update-000000007.pth"
    again = Learner(algo, env.obs_shape, env.n_uvs, env.action_dims)
    resumed = resume_training(tmp_path, again)
    assert resumed is not None and (resumed.env_steps, resumed.episodes, resumed.fresh_transitions) == (1200, 5, 900)
    assert again.updates == 7
    other = Learner(make_algo_config("impala", conv_channels=(4, 8), fc_width=32), env.obs_shape, env.n_uvs,
                    env.action_dims)
    with pytest.raises(CheckpointError, match="fc_width 16 there, 32 now"):
        resume_training(tmp_path, other)
    assert resume_training(tmp_path / "empty", again) is None
