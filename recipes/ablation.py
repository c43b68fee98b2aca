"""TOPIC ablations (Hydra multirun + table): `python recipes/ablation.py --config-name ablation_lambda|ablation_projection|ablation_prompts|ablation_base_tasks suite=mini`."""

import sys
from pathlib import Path

import hydra

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fsail import run  # noqa: E402


@hydra.main(config_path="config", config_name="ablation_lambda", version_base="1.3")
def main(cfg):
    return run(cfg)


if __name__ == "__main__":
    main()
