"""Task lookup (TSP/TOPIC find a task from its instruction) on wordings it never registered.

Two kinds of held-out wording, each looked up as TSP/TOPIC look up an evaluation episode
(:class:`~topic_rl.modules.tsp.InstructionTaskLookup`, frozen MiniLM embeddings):

- leave-one-out over the suite's ``paraphrases``: each task registered with its instruction
  and its other paraphrases, the one left out looked up;
- the suite's ``eval_paraphrases`` (never registered, never trained on), every task registered
  with its instruction and all its paraphrases.

Each query comes with an observation of its task, as in an episode: a real reset of its env
at an evaluation seed (its layout, and its scene). Tasks with the same layout also get scene
keys from their demos (the demo cache; the command that makes missing ones is printed).
``--no-observation`` looks up from the instruction alone.
``--margin`` reports how many picks the margin rule would call ambiguous. Last line: JSON
(``paraphrase_accuracy`` over both kinds, ``per_task``, and the instruction-only figure).

    python tools/bench_lookup.py [--suite envs/fsail15.yaml] [--margin 0.02]
"""

from __future__ import annotations

import argparse
import json

import topic_rl  # noqa: F401


def task_observations(suite, episodes: int) -> dict[str, list]:
    """Per task, the first observation of ``episodes`` evaluation episodes (real env resets)."""
    import torch
    from tensordict import TensorDict

    from topic_rl.envs import make_env

    out = {}
    for task in suite.tasks:
        env = make_env(task, suite)
        try:
            out[task.name] = [env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, []))["observation"].clone()
                              for seed in list(task.eval_seeds)[:episodes]]
        finally:
            env.close()
    return out


def scene_sources(suite, observations) -> dict:
    """The demos of every task whose layout another task shares (their scene keys)."""
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.store import load_demos
    from topic_rl.modules.tsp import observation_signature

    layouts: dict = {}
    for name, obs in observations.items():
        layouts.setdefault(observation_signature(obs[0]), []).append(name)
    shared = [n for names in layouts.values() if len(names) > 1 for n in names]
    hint = f"python tools/make_demos.py --suite {suite.path} --tasks {' '.join(shared)}"
    return {n: load_demos(demo_entry(suite.task(n)), regenerate_hint=hint) for n in shared}


def build(suite, encoder, observations, demos, margin: float, leave_out: tuple[str, int] | None = None):
    from topic_rl.modules.tsp import InstructionTaskLookup, observation_signature

    lookup = InstructionTaskLookup(suite.instructions, encoder, margin=margin)
    for slot, task in enumerate(suite.tasks):
        ids = [task.instruction_id, *task.paraphrase_ids]
        if leave_out is not None and leave_out[0] == task.name:
            ids.remove(leave_out[1])
        obs = observations.get(task.name)
        lookup.register(slot, ids, None if obs is None else observation_signature(obs[0]))
        if task.name in demos:
            lookup.register_scene(slot, demos[task.name]["observation"], demos[task.name]["episode"])
    return lookup


def queries(suite):
    """``(kind, task slot, instruction id, leave_out)`` of every held-out wording."""
    for slot, task in enumerate(suite.tasks):
        for pid in task.paraphrase_ids:
            yield "leave_one_out", slot, pid, (task.name, pid)
        for pid in task.eval_paraphrase_ids:
            yield "eval_paraphrases", slot, pid, None


def measure(suite, encoder, observations, demos, margin: float) -> dict:
    import torch

    full = build(suite, encoder, observations, demos, margin)
    per_task = {t.name: [0, 0] for t in suite.tasks}
    kinds: dict[str, list[int]] = {}
    misses, ambiguous = [], 0
    for n, (kind, slot, pid, leave_out) in enumerate(queries(suite)):
        task = suite.tasks[slot]
        lookup = full if leave_out is None else build(suite, encoder, observations, demos, margin, leave_out)
        obs = observations.get(task.name)
        # each query from another episode's start
        picked, _, amb = lookup.resolve(torch.tensor(pid), observation=None if obs is None else obs[n % len(obs)])
        hit = int(picked) == slot
        per_task[task.name][0] += hit
        per_task[task.name][1] += 1
        kinds.setdefault(kind, [0, 0])
        kinds[kind][0] += hit
        kinds[kind][1] += 1
        ambiguous += bool(amb)
        if not hit:
            misses.append(f"{kind}: {suite.instructions[pid]!r} ({task.name}) -> {suite.tasks[int(picked)].name}")
    hits = sum(h for h, _ in per_task.values())
    total = sum(n for _, n in per_task.values())
    return {"accuracy": round(hits / total, 4), "queries": total,
            "per_kind": {k: round(h / n, 4) for k, (h, n) in kinds.items()},
            "per_task": {k: round(h / n, 4) for k, (h, n) in per_task.items()},
            "ambiguous": ambiguous, "misses": misses}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="envs/fsail15.yaml")
    parser.add_argument("--margin", type=float, default=0.0, help="cosine margin of the ambiguity rule")
    parser.add_argument("--no-observation", action="store_true", help="the instruction alone")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation resets per task the queries come from")
    args = parser.parse_args()
    from topic_rl.envs import load_suite
    from topic_rl.modules.text import FrozenTextEncoder

    suite = load_suite(args.suite)
    missing = [t.name for t in suite.tasks if not t.eval_paraphrase_ids]
    if missing:
        raise SystemExit(f"{args.suite}: tasks {missing} have no eval_paraphrases to look up")
    encoder = FrozenTextEncoder()
    observations = {} if args.no_observation else task_observations(suite, args.episodes)
    demos = scene_sources(suite, observations) if observations else {}
    result = measure(suite, encoder, observations, demos, args.margin)
    text_only = measure(suite, encoder, {}, {}, args.margin) if observations else result
    for miss in result["misses"]:
        print("miss:", miss)
    print(json.dumps({"suite": suite.name, "tasks": len(suite.tasks), "queries": result["queries"],
                      "observation": bool(observations), "scene_keys": sorted(demos), "paraphrase_accuracy": result["accuracy"],
                      "per_kind": result["per_kind"], "min_task_accuracy": min(result["per_task"].values()),
                      "per_task": result["per_task"], "margin": args.margin, "ambiguous": result["ambiguous"],
                      "instruction_only_accuracy": text_only["accuracy"],
                      "chance": round(1 / len(suite.tasks), 4)}))


if __name__ == "__main__":
    main()
