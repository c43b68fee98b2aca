"""How well a base-session checkpoint fits its own training data, task by task.

The BC loss (normalised action units, eval mode: no observation noise) of a finished or
interrupted ``recipes/base.py`` run on ``--samples`` chunks drawn from each base task's
training demos. A task whose loss stays high is underfit; a task that fits as well as the
others and still fails in closed loop is limited by something else (compounding errors,
precision the regression target averages away). Last line: JSON of the per-task losses.

    python tools/bench_base_fit.py outputs/base/fsail15/defaults_s8000 [--samples 2000]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path, help="a recipes/base.py run folder (with .hydra/ and policy.pt)")
    parser.add_argument("--samples", type=int, default=2000, help="chunks per task")
    args = parser.parse_args()
    from utils import load_base_run

    torch.set_num_threads(1)
    _, _, base, policy, trainer = load_base_run(args.run)
    policy.eval()  # chunks are drawn by the buffers' generator, seeded by the run's seed
    losses = {}
    with torch.no_grad():
        for task in base.task_names:
            buffer, total, n = base.task_buffer(task), 0.0, 0
            while n < args.samples:
                k = min(500, args.samples - n)
                total += trainer.loss(buffer.sample(k))["loss_bc"].item() * k
                n += k
            losses[task] = total / n
            print(f"{task:20s} {losses[task]:.4f}")
    mean = sum(losses.values()) / len(losses)
    print(f"{'mean':20s} {mean:.4f}   (step {trainer.step} of {trainer.cfg.steps})")
    print(json.dumps({"run": str(args.run), "step": trainer.step, "mean_loss": mean,
                      "task_loss": losses}))


if __name__ == "__main__":
    main()
