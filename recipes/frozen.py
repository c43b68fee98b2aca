"""FSAIL run of the `frozen` method: `python recipes/frozen.py suite=mini shots=1 seed=0`."""

import sys
from pathlib import Path

import hydra

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fsail import run  # noqa: E402


@hydra.main(config_path="config", config_name="frozen", version_base="1.3")
def main(cfg):
    return run(cfg)


if __name__ == "__main__":
    main()
