"""`atlasvla collect`: real expert rollouts written as HDF5, resumable, via the CLI dispatcher."""

from __future__ import annotations

import os

import numpy as np
import pytest

from atlasvla.training.dataset import list_episodes, load_index, read_episode


@pytest.mark.slow
def test_collect_twice_is_resumable(tmp_path, capsys):
    from atlasvla.cli import main

    out = str(tmp_path / "demos")
    argv = [
        "collect",
        "--task",
        "pick-place",
        "--episodes",
        "2",
        "--out",
        out,
        "--seed",
        "7",
        "--workers",
        "2",
        "--image-size",
        "128",
        "--no-progress",
    ]
    assert main(argv) == 0
    paths = list_episodes(out)
    assert [os.path.basename(p) for p in paths] == ["episode_000000.h5", "episode_000001.h5"]
    mtimes = [os.stat(p).st_mtime_ns for p in paths]
    for i, p in enumerate(paths):
        ep = read_episode(p)
        assert ep.wrist_rgb is not None and ep.actions is not None and ep.ee_pose is not None
        assert ep.success and ep.task == "pick-place" and ep.seed == 7 + i
        assert ep.wrist_rgb.shape[1:] == (128, 128, 3) and ep.intrinsics["width"] == 128
        assert 20 < ep.num_steps <= 150
        assert set(np.unique(ep.actions[:, 6])) == {0.0, 1.0}
        # the recorded actions explain the recorded motion (DELTA_EE, base frame)
        dp = np.diff(ep.ee_pose[:, :3, 3], axis=0)
        assert np.median(np.abs(dp - ep.actions[:-1, :3])) < 0.004
    index = load_index(out)
    assert index["num_episodes"] == 2 and index["tasks"] == {"pick-place": 2}
    capsys.readouterr()

    # second run: nothing new
    from atlasvla.training.collect import collect

    summary = collect("pick-place", 2, out, seed=7, workers=2, image_size=128, progress=False)
    assert summary["skipped_existing"] == 2 and summary["written"] == 0 and summary["expert_attempts"] == 0
    assert [os.stat(p).st_mtime_ns for p in list_episodes(out)] == mtimes
    # a stale temp file of an interrupted write is cleaned up; one more episode is appended
    open(os.path.join(out, ".episode_000002.h5.x.tmp"), "wb").close()
    summary = collect("pick-place", 3, out, seed=7, workers=1, image_size=128, progress=False)
    assert summary["removed_temp"] == 1 and summary["written"] == 1 and summary["skipped_existing"] == 2
    assert len(list_episodes(out)) == 3 and load_index(out)["num_episodes"] == 3


def test_collect_rejects_unknown_task(tmp_path):
    from atlasvla.training.collect import collect

    with pytest.raises(ValueError, match="unknown task"):
        collect("juggle", 1, str(tmp_path), progress=False)


def test_collect_with_perturb_records_clean_actions_of_a_pushed_arm(tmp_path):
    from atlasvla.training.collect import collect
    from atlasvla.training.dataset import read_episode

    def drift(ep):  # how far the arm's path departs from what its recorded actions describe (m)
        return np.abs(np.cumsum(np.diff(ep.ee_pose[:, :3, 3], axis=0)[:, :2] - ep.actions[:-1, :2], axis=0)).max()

    eps = {}
    for name, sigma in (("dart", 0.02), ("plain", 0.0)):
        out = str(tmp_path / name)
        assert (
            collect("pick-place", 1, out, seed=3, workers=1, image_size=128, progress=False, perturb=sigma)["written"]
            == 1
        )
        eps[name] = read_episode(list_episodes(out)[0])
    ep = eps["dart"]
    assert ep.actions is not None
    assert ep.success and ep.metadata["perturb_sigma_m"] == 0.02 and eps["plain"].metadata["perturb_sigma_m"] == 0.0
    assert np.all(np.abs(ep.actions[:, :3]) <= 0.05 + 1e-6)  # recorded: the expert's clean actions
    assert drift(ep) > drift(eps["plain"]) + 0.01
