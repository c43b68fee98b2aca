import sys
from pathlib import Path

from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "recipes"))

from utils import config_hash  # noqa: E402


def test_config_hash_takes_configs_and_plain_values_alike():
    cfg = OmegaConf.create({"steps": 10, "lr": 1e-3})
    assert config_hash(cfg, 0) == config_hash({"lr": 1e-3, "steps": 10}, 0)  # same content, same folder
    signature = {"base_prompts": True, "num_prompts": 5}
    assert config_hash(cfg, 0, signature) != config_hash(cfg, 0)  # a method's own base gets its own folder
    assert config_hash(cfg, 0, signature) != config_hash(cfg, 0, {**signature, "num_prompts": 3})
