"""The kill soak's bookkeeping (experiments/soak_kills.py), on recorded lives: no process runs."""

from __future__ import annotations

from experiments.soak_kills import count_steps_lost


def life(mode, resumed_from, last_logged_step, killed=True):
    return {"mode": mode, "killed": killed, "resumed_from": resumed_from, "last_logged_step": last_logged_step}


def test_a_start_up_kill_loses_nothing_and_is_not_read_as_a_resume_from_zero():
    # A life trains to 20 with checkpoint 10 finished; two start-up kills follow (they die before
    # their imports end: no resume line); the next life resumes from 10.
    lives = [life("train", None, 20), life("startup", None, 20), life("startup", None, 20),
             life("save", 10, 21), life(None, 20, 40, killed=False)]
    count_steps_lost(lives)
    assert [x.get("steps_lost") for x in lives] == [10, 0, 0, 1, None]


def test_a_fresh_start_counts_from_step_zero():
    lives = [life("save", None, 5), life("train", None, 9), life(None, None, 12, killed=False)]
    count_steps_lost(lives)
    assert [x.get("steps_lost") for x in lives] == [5, 9, None]


def test_a_last_kill_without_a_following_life_has_no_count():
    lives = [life("train", 5, 12)]
    count_steps_lost(lives)
    assert "steps_lost" not in lives[0]


def test_the_synchronous_soak_trains_with_synchronous_checkpoints(tmp_path):
    from experiments.soak_kills import SYNC_OVERRIDES, train_command
    from hrjax.config import load_config

    command = train_command(tmp_path, 20, 5, SYNC_OVERRIDES)
    overrides = command[command.index("--set") + 1:]
    config = load_config("cpu_test", overrides)
    assert not config.train.async_checkpoints and config.train.checkpoint_every == 5
    assert load_config("cpu_test", train_command(tmp_path, 20, 5)[-2:]).train.async_checkpoints
