import sys
from pathlib import Path
from types import SimpleNamespace

import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "recipes"))

from utils import config_hash  # noqa: E402


def test_config_hash_takes_configs_and_plain_values_alike():
    cfg = OmegaConf.create({"steps": 10, "lr": 1e-3})
    assert config_hash(cfg, 0) == config_hash({"lr": 1e-3, "steps": 10}, 0)  # same content, same folder
    signature = {"base_prompts": True, "num_prompts": 5}
    assert config_hash(cfg, 0, signature) != config_hash(cfg, 0)  # a method's own base gets its own folder
    assert config_hash(cfg, 0, signature) != config_hash(cfg, 0, {**signature, "num_prompts": 3})


def test_a_diffusion_head_without_action_normalisation_is_warned_about(demo_cache, tiny_suite):
    import pytest
    from utils import make_base_policy

    from topic_rl.data.buffers import build_session_buffers
    from topic_rl.modules.policy import action_head
    from topic_rl.modules.text import FrozenTextEncoder

    cfg = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "base.yaml")
    cfg.policy.update(width=16, depth=1, horizon=4, head="diffusion", action="dense")
    cfg.train.action_norm = False
    partition = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=0, root=demo_cache).partition(0)
    with pytest.warns(UserWarning, match="train.action_norm=true"):
        policy = make_base_policy(cfg, tiny_suite, partition, FrozenTextEncoder())
    assert torch.equal(action_head(policy).action_scale, torch.ones(7))  # left unfitted, as asked


def test_a_removed_policy_option_is_refused_by_name(tiny_suite):
    import pytest
    from utils import make_cfg_policy

    cfg = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "base.yaml")
    OmegaConf.set_struct(cfg, False)
    cfg.policy.state_value_mixing = "film"  # what `+policy.state_value_mixing=film` sets
    with pytest.raises(ValueError, match="policy.state_value_mixing='film': the option was removed"):
        make_cfg_policy(cfg, tiny_suite, encoder=None)
    from utils import check_removed_options

    for name, value, note in (("keypose_offsets", "mix", "keypose-templates"), ("keypose_samples", "all", "superseded"),
                              ("head_pool", "attention", "dense-chunks")):
        with pytest.raises(ValueError, match=f"policy.{name}='{value}'.*removed.*{note}"):
            check_removed_options({name: value})
    # a saved run's config holding the value that was kept reads as before
    check_removed_options({"keypose_offsets": "choose", "keypose_samples": "arrivals", "head_pool": "mean"})


def test_joint_velocities_default_to_what_each_action_space_needs(tiny_suite):
    import pytest
    from utils import make_cfg_policy

    from topic_rl.modules.text import FrozenTextEncoder
    from topic_rl.modules.tokenizers import StateDictTokenizer

    encoder = FrozenTextEncoder()
    cfg = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "base.yaml")
    cfg.policy.update(width=16, depth=1, horizon=4)
    assert cfg.policy.joint_velocities is None

    def read(action, value=None):
        cfg.policy.update(action=action, joint_velocities=value)
        policy = make_cfg_policy(cfg, tiny_suite, encoder=encoder)
        return next(m for m in policy.modules() if isinstance(m, StateDictTokenizer)).joint_velocities

    # key poses are queried where the executor has settled the arm; a dense controller needs them
    assert read("keypose") is False and read("dense") is True
    assert read("keypose", True) is True
    with pytest.raises(ValueError, match="policy.joint_velocities must be true, false or null"):
        read("keypose", "no")


def test_tools_build_the_recipes_policy_with_a_saved_policys_own_settings(tmp_path):
    """``tools/bench_keypose_shots.py`` and ``tools/trace_keyposes.py`` build their policy
    from the FSAIL recipe's config (they once built make_policy's defaults, another head),
    a saved policy's settings over it, the command line's over both."""
    import pytest
    from utils import read_policy_file, saved_policy_config, write_base_fingerprint

    recipe = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "fsail.yaml")
    assert saved_policy_config(None).policy == recipe.policy
    saved = {"policy": {}, "fingerprint": {"policy": {**recipe.policy, "keypose_anchors": "held"}, "seed": 0}}
    torch.save(saved, tmp_path / "p.pt")
    read = read_policy_file(tmp_path / "p.pt", "--policy")
    assert saved_policy_config(read).policy.keypose_anchors == "held"
    cfg = saved_policy_config(read, ["policy.keypose_anchors=true", "policy.keypose_min_move=null"])
    assert cfg.policy.keypose_anchors is True and cfg.policy.keypose_min_move is None
    torch.save({"w": torch.zeros(1)}, tmp_path / "bare.pt")  # a grid's shared base: a bare state dict
    assert read_policy_file(tmp_path / "bare.pt", "--base-policy")["fingerprint"] is None
    # ... whose settings the grid writes beside it (toward frames add no weights to tell them by)
    base = tmp_path / "base" / "seed0-abc"
    base.mkdir(parents=True)
    torch.save({"w": torch.zeros(1)}, base / "policy.pt")
    cfg = OmegaConf.merge(recipe, {"policy": {"keypose_toward_frames": True}})
    write_base_fingerprint(base, cfg, SimpleNamespace(name="mini"))
    read = read_policy_file(base / "policy.pt", "--base-policy")
    assert saved_policy_config(read).policy.keypose_toward_frames is True
    with pytest.raises(SystemExit, match="--policy .*missing.pt: no such file"):
        read_policy_file(tmp_path / "missing.pt", "--policy")
    with pytest.raises(Exception, match="keypose_anchor"):  # a misspelt setting is refused
        saved_policy_config(None, ["policy.keypose_anchor=true"])


def test_a_policy_saved_before_the_removed_options_loads_as_it_acted(tiny_suite):
    """A saved key-pose policy from before 2026-12-21 (its settings name the removed options
    at their kept values, its head holds the mixed offsets' unused gripper layer) loads; a
    removed option set otherwise, saved or on a tool's command line, is refused by name."""
    import pytest
    from utils import make_cfg_policy, recipe_config, saved_policy_config

    from topic_rl.modules.text import FrozenTextEncoder

    recipe = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "fsail.yaml")
    old = {**recipe.policy, "keypose_offsets": "choose", "keypose_samples": "arrivals", "head_pool": "mean",
           "width": 32, "depth": 1}
    cfg = saved_policy_config({"policy": {}, "fingerprint": {"policy": old}})
    assert "keypose_offsets" not in cfg.policy and cfg.policy.width == 32
    policy = make_cfg_policy(cfg, tiny_suite, encoder=FrozenTextEncoder())
    state = policy.state_dict()
    head = next(k for k in state if k.endswith("proto_gripper")).removesuffix("proto_gripper")
    state[head + "gripper.weight"], state[head + "gripper.bias"] = torch.zeros(1, 256), torch.zeros(1)
    policy.load_state_dict(state)  # strict: the old layer is dropped, nothing else is missing
    with pytest.raises(ValueError, match="policy.keypose_offsets='mix'.*removed"):
        saved_policy_config({"policy": {}, "fingerprint": {"policy": {**old, "keypose_offsets": "mix"}}})
    with pytest.raises(ValueError, match="policy.keypose_samples='all'.*removed"):
        recipe_config("fsail", ["policy.keypose_samples=all"])
    with pytest.raises(ValueError, match="policy.head_pool='attention'.*removed"):  # a tool's --override
        saved_policy_config(None, ["policy.head_pool=attention"])
    assert "keypose_samples" not in recipe_config("fsail", ["policy.keypose_samples=arrivals"]).policy


def test_toward_frames_in_the_sessions_only_share_the_base_without_them():
    from omegaconf import OmegaConf
    from utils import base_session_policy, recipe_config

    policy = recipe_config("fsail").policy
    sessions = OmegaConf.merge(policy, {"keypose_toward_frames": "sessions"})
    always = OmegaConf.merge(policy, {"keypose_toward_frames": True})
    assert config_hash(base_session_policy(sessions)) == config_hash(base_session_policy(policy))
    assert config_hash(base_session_policy(always)) != config_hash(base_session_policy(policy))
    assert sessions.keypose_toward_frames == "sessions"  # the run's own config keeps its setting
