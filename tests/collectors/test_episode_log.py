"""EpisodeLog.covered_by: which logged evaluation's episodes a new one may take, on hand-written logs."""
import pytest

from aed_rl.collectors.episode_log import EPISODE_LOG_NAME, EpisodeLog

SETTINGS = {"tasks": ["reach", "push"], "episodes_per_task": 3, "seed": 0, "task_set_seed": 1, "max_steps": 50,
            "env_kwargs": {"image_size": 64}, "video_episodes": 0}


def _logged(path, settings=SETTINGS, seconds=8.0):
    """A finished log of 3 episodes of each task, 10 env steps each but push's last (20); ``seconds`` in all."""
    log = EpisodeLog(path / EPISODE_LOG_NAME, settings)
    records = [{"task": t, "episode": e, "seed": e, "success": e != 1, "length": 20 if (t, e) == ("push", 2) else 10}
               for t in settings["tasks"] for e in range(settings["episodes_per_task"])]
    log.start()
    log.append(records, seconds)
    return records


def test_fewer_episodes_of_fewer_tasks_are_the_first_ones_logged(tmp_path):
    records = _logged(tmp_path / "a")
    ours = EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS | {"tasks": ["push"], "episodes_per_task": 2})
    taken, seconds, source = ours.covered_by([tmp_path / "missing", tmp_path / "a"])
    assert taken == records[3:5] and source == tmp_path / "a" / EPISODE_LOG_NAME
    assert seconds == pytest.approx(8.0 * 20 / 70)  # 20 of the source's 70 env steps


@pytest.mark.parametrize("ours", [
    SETTINGS | {"episodes_per_task": 4},                # more episodes than were logged
    SETTINGS | {"tasks": ["reach", "door"]},            # a task that was not
    SETTINGS | {"max_steps": 40},                       # another step limit: other episodes
    SETTINGS | {"envs": 2},                             # batched: its noise depends on the batch
    SETTINGS | {"video_episodes": 1},                   # videos the source did not record
    SETTINGS | {"policy_settings": {"n": 16}},          # another policy
])
def test_what_the_log_does_not_cover_is_not_taken(tmp_path, ours):
    _logged(tmp_path / "a")
    assert EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, ours).covered_by([tmp_path / "a"]) == ([], 0.0, None)


def test_a_batched_source_is_not_taken(tmp_path):
    _logged(tmp_path / "a", SETTINGS | {"envs": 4})
    assert EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS).covered_by([tmp_path / "a"]) == ([], 0.0, None)
