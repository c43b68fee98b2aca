import pytest
import torch

from topic_rl.envs import ManiSkillEnv
from topic_rl.modules.policy import make_policy, state_tokenizer
from topic_rl.modules.text import FrozenTextEncoder
from topic_rl.modules.tokenizers import IMAGE_GROUPS, RGBDTokenizer


@pytest.fixture(scope="module")
def rgbd_obs():
    env = ManiSkillEnv("PickCube-v1", obs_mode="rgbd", control_mode="pd_ee_delta_pose", max_episode_steps=5)
    td = torch.stack([env.reset(), env.reset()])
    env.close()
    return td


def test_rgbd_policy_on_a_real_observation(rgbd_obs):
    obs = rgbd_obs["observation"]
    cameras = sorted(obs["sensor_data"].keys())
    h, w = obs["sensor_data", cameras[0], "rgb"].shape[-3:-1]
    proprio = list(obs.exclude(*IMAGE_GROUPS).keys(True, True))
    torch.manual_seed(0)
    policy = make_policy(["pick up the cube"], FrozenTextEncoder(), proprio, action_dim=7, horizon=4,
                         width=32, depth=1, cameras=cameras, image_size=(h, w), patch_size=32)
    tokenizer = state_tokenizer(policy)
    names = dict(tokenizer.names)
    # the whole observation, camera data included: only proprioception is registered and fitted
    tokenizer.register_observations([obs], FrozenTextEncoder())
    assert tokenizer.names == names
    assert sorted(tokenizer.fit_normalization([obs])) == sorted(names)
    batch = rgbd_obs.select("observation", "instruction").clone()
    out = policy(batch.clone())
    patches = len(cameras) * (h // 32) * (w // 32)
    assert out["obs_tokens", "tokens"].shape == (2, patches + len(proprio), 32)
    assert out["action_chunk"].shape == (2, 4, 7)
    dark = batch.clone()
    dark["observation", "sensor_data", cameras[0], "rgb"].zero_()
    assert not torch.allclose(policy(dark)["action_chunk"], out["action_chunk"])


def test_rgbd_policy_adds_observation_noise_to_proprioception_in_training_only():
    encoder = FrozenTextEncoder()
    policy = make_policy(["pick up the cube"], encoder, [("agent", "qpos")], action_dim=7, horizon=4,
                         width=16, depth=1, cameras=["base_camera"], image_size=(32, 32),
                         patch_size=16, obs_noise=0.1)
    tokenizer = state_tokenizer(policy)
    assert tokenizer.obs_noise == 0.1
    from tensordict import TensorDict

    obs = TensorDict({"agent": {"qpos": torch.zeros(2, 9)}}, [2])
    tokenizer.train()
    assert not torch.equal(tokenizer(obs)[0], tokenizer(obs)[0])
    tokenizer.eval()
    assert torch.equal(tokenizer(obs)[0], tokenizer(obs)[0])


def test_rgbd_tokenizer_errors_name_the_camera():
    tok = RGBDTokenizer(16, ["hand_camera"], (64, 64), patch_size=16)
    from tensordict import TensorDict

    cam = {"rgb": torch.zeros(1, 32, 32, 3, dtype=torch.uint8), "depth": torch.zeros(1, 32, 32, 1, dtype=torch.int16)}
    with pytest.raises(KeyError, match="camera 'hand_camera' not in the observation"):
        tok(TensorDict({"sensor_data": {"base_camera": cam}}, [1]))
    with pytest.raises(ValueError, match=r"gives \(32, 32\) images"):
        tok(TensorDict({"sensor_data": {"hand_camera": cam}}, [1]))
    with pytest.raises(ValueError, match="must divide"):
        RGBDTokenizer(16, ["c"], (64, 60), patch_size=16)
