"""The environment contract (atlasvla_client.envs.environment) that drive_episode takes: the pybullet Panda implements
it, its observations pass the contract's check, and an observation that breaks it is refused naming the key."""

import numpy as np
import pytest

from atlasvla_client.envs.environment import Environment, check_observation


def test_the_pybullet_panda_is_an_environment_whose_observations_keep_the_contract(make_env):
    env = make_env("pick-place")
    assert isinstance(env, Environment)
    obs = env.reset(seed=3)
    check_observation(obs, env.intrinsics)
    check_observation(env.step(np.zeros(7)), env.intrinsics)


@pytest.mark.parametrize(
    "change, named",
    [
        ({"rgb": np.zeros((8, 8), np.uint8)}, "rgb"),
        ({"rgb": np.zeros((8, 8, 3), np.float32)}, "rgb"),
        ({"depth": np.zeros((4, 4), np.float32)}, "depth"),
        ({"ee_pose": np.full((4, 4), np.nan)}, "ee_pose"),
        ({"gripper": 1.5}, "gripper"),
    ],
)
def test_an_observation_that_breaks_the_contract_is_refused_naming_the_key(change, named):
    obs = {"rgb": np.zeros((8, 8, 3), np.uint8), "depth": None, "ee_pose": np.eye(4), "gripper": 0.0}
    obs.update(joints=np.zeros(7), success=False)
    check_observation(obs)
    with pytest.raises(ValueError, match=named):
        check_observation({**obs, **change})
    with pytest.raises(ValueError, match="missing"):
        check_observation({k: v for k, v in obs.items() if k != "joints"})
