"""Instruction-only task lookup on paraphrases the policy never trains on.

Registers each task's training instruction (as TSP/TOPIC do), then looks up every
paraphrase in the suite file and counts how many find their own task. Last line: JSON.

    python tools/bench_lookup.py [--suite envs/fsail15.yaml]
"""

from __future__ import annotations

import argparse
import json

import topic_rl  # noqa: F401


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default="envs/fsail15.yaml")
    args = parser.parse_args()
    from topic_rl.envs import load_suite
    from topic_rl.modules.text import FrozenTextEncoder
    from topic_rl.modules.tsp import InstructionTaskLookup

    suite = load_suite(args.suite)
    lookup = InstructionTaskLookup(suite.instructions, FrozenTextEncoder())
    for slot, task in enumerate(suite.tasks):
        lookup.register(slot, [task.instruction_id])
    per_task, misses = {}, []
    for slot, task in enumerate(suite.tasks):
        found = lookup.lookup(list(task.paraphrase_ids))
        per_task[task.name] = sum(f == slot for f in found) / len(found)
        misses += [f"{suite.instructions[p]!r} -> {suite.tasks[f].name}"
                   for p, f in zip(task.paraphrase_ids, found) if f != slot]
    for miss in misses:
        print("miss:", miss)
    total = sum(len(t.paraphrase_ids) for t in suite.tasks)
    print(json.dumps({"suite": suite.name, "tasks": len(suite.tasks), "paraphrases": total,
                      "paraphrase_accuracy": round(1 - len(misses) / total, 4),
                      "chance": round(1 / len(suite.tasks), 4), "per_task": per_task}))


if __name__ == "__main__":
    main()
