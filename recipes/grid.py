"""The FSAIL grid: methods x shots x seeds (Hydra multirun), then the comparison report.

    python recipes/grid.py suite=mini
    python recipes/grid.py suite=fsail15 seed=0,1,2 train.steps=8000 eval.repeats=5

Every job is one :mod:`fsail` run; the base session is trained once per seed and shared
(see :mod:`fsail` for which methods share it).
When the multirun ends the report (``<out_root>/report``) is written and printed.
"""

import sys
from pathlib import Path

import hydra

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fsail import run  # noqa: E402


@hydra.main(config_path="config", config_name="grid", version_base="1.3")
def main(cfg):
    return run(cfg)


if __name__ == "__main__":
    main()
