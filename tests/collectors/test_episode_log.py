"""EpisodeLog.covered_by: which logged episodes a new evaluation may take, on hand-written logs."""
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
    assert taken == [dict(r, video=None) for r in records[3:5]] and source == tmp_path / "a" / EPISODE_LOG_NAME
    assert seconds == pytest.approx(8.0 * 20 / 70)  # 20 of the source's 70 env steps


def test_more_episodes_or_other_tasks_take_what_was_logged(tmp_path):
    records = _logged(tmp_path / "a")
    ours = EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS | {"tasks": ["door", "push"], "episodes_per_task": 5})
    taken, seconds, _ = ours.covered_by([tmp_path / "a"])
    assert taken == [dict(r, video=None) for r in records[3:]]  # push's 3 episodes: door and push's episodes 3 and 4 run
    assert seconds == pytest.approx(8.0 * 40 / 70)


def test_the_log_that_holds_the_most_gives_them_without_videos(tmp_path):
    EpisodeLog(tmp_path / "killed" / EPISODE_LOG_NAME, SETTINGS).start()  # killed before its first episode
    _logged(tmp_path / "one", SETTINGS | {"episodes_per_task": 1})
    records = _logged(tmp_path / "a", SETTINGS | {"video_episodes": 1})
    log = tmp_path / "a" / EPISODE_LOG_NAME
    log.write_text(log.read_text().replace('"length": 10}', '"length": 10, "video": "a/videos/reach-0.mp4"}', 1))
    ours = EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS)
    taken, _, source = ours.covered_by([tmp_path / "killed", tmp_path / "one", tmp_path / "a"])
    assert source == log and taken == [dict(r, video=None) for r in records]


def test_corrupt_lines_are_skipped(tmp_path):
    records = _logged(tmp_path / "a")
    log = tmp_path / "a" / EPISODE_LOG_NAME
    lines = log.read_text().splitlines()
    lines[2:2] = ["null", "{}", '{"seconds": 1.0, "record": [1]}', '{"seconds": 1.0, "record": {"task": "reach"}}']
    log.write_bytes(("\n".join(lines) + "\n").encode() + b'{"seconds": 9.0, "record": {"task": "\xff')
    taken, _, _ = EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS).covered_by([log])
    assert taken == [dict(r, video=None) for r in records]


@pytest.mark.parametrize("ours", [
    SETTINGS | {"max_steps": 40},                       # another step limit: other episodes
    SETTINGS | {"envs": 2},                             # batched: its noise depends on the batch
    SETTINGS | {"video_episodes": 1},                   # videos the source did not record
    SETTINGS | {"policy_settings": {"n": 16}},          # another policy
])
def test_other_settings_give_nothing(tmp_path, ours):
    _logged(tmp_path / "a")
    assert EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, ours).covered_by([tmp_path / "a"]) == ([], 0.0, None)


def test_a_batched_source_is_not_taken(tmp_path):
    _logged(tmp_path / "a", SETTINGS | {"envs": 4})
    assert EpisodeLog(tmp_path / "b" / EPISODE_LOG_NAME, SETTINGS).covered_by([tmp_path / "a"]) == ([], 0.0, None)
