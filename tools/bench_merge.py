"""What TOPIC's CES merge leaves of a new task, in BC loss on that task's own shots.

Loads a finished (or checkpointed) ``topic`` run folder of ``recipes/fsail.py`` (its
``results.json`` and ``checkpoint.pt``, as ``tools/bench_stage2.py`` does) and, for every
incremental task the checkpoint has seen, evaluates the BC loss (the training loss; eval
mode) on fixed batches of the task's session samples under:

- ``plain``: ``W_base`` without prompts; ``prompts``: ``W_base`` with the task's prompts;
- ``own``: the task's prompts with its own trained head ``W_j`` (what the merge is fed);
- ``merged``: the task's prompts with the merge ``W_hat_j`` of its own session (the head it
  is served with in that session: with TOPIC's own templates, its templates refitted to the
  merge); ``latest``: with the head every seen task acts with at the
  checkpoint (the paper's shared head: the newest merge; absent with ``task_heads``);
- ``share_<a>``: the task's prompts with ``W_base + a (W_j - W_base)``, the straight line
  from the base head to its own (``a`` = 0, 0.2, ... 1): how much of ``W_j``'s change the
  task needs. The paper's merge gives ``W_j`` a ``lambda1`` share;
- ``refit`` (``--refit-steps N``): the task's prompts re-trained for N BC steps on its shots
  against the frozen merge (R and every head untouched; on a copy, the run is not changed):
  how far prompts alone carry the task through the merged head.

Each head acts with the templates the task may choose (those seeded by its session's end).
``--fit`` (key-pose runs) adds, per incremental task, how its first predicted key pose fits
the demos' (``fit``: the share within 2 cm with the right gripper command; ``gripper``: the
share with the right command), on its shots and on its pool's other demos (``heldout``,
where the pool has more than the shots), under ``own``, ``merged`` and ``latest``, and under
``latest`` with one group of the head's shared parameters (``SHARED_GROUPS``) taken back
from the head of the task's own session (``latest+<group>``): which shared weights a later
merge moved that the task needed.
``--episodes N`` also rolls out each incremental task (its run's evaluation seeds and
settings) under ``own`` and ``merged``: ``success`` in the JSON; ``--tasks A,B`` limits it.
Last line: JSON with the per-task losses and the mean ``merged / own`` ratio.

    python tools/bench_merge.py outputs/demo/mini/topic/5shot/seed0 [--batches 4] [--refit-steps 150 --refit-lr 3e-3]
        [--episodes 5 [--tasks UnstackCube]] [--fit]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_stage2 import load_run, run_evaluator  # noqa: E402

SHARES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
# the key-pose head's parameters every template shares, by what they decide (KeyPoseHead)
SHARED_GROUPS = {"frame_pointer": ("frame_query", "frame_key", "world_key", "aligned_key"),
                 "anchor_pointer": ("anchor_query", "anchor_key", "tcp_anchor_key"),
                 "trunk": ("trunk",), "template_logits": ("proto_logits",)}
FIT_POS = 0.02  # m: a predicted key pose this close to the demo's, with its gripper command, fits it


def merge_losses(strategy, stream, batches: int = 4, batch_size: int = 256, refit_steps: int = 0,
                 refit_lr: float | None = None) -> dict[str, dict[str, float]]:
    """Per incremental task seen: its BC losses under the heads of the module docstring."""
    from topic_rl.continual.trainer import BCTrainer, batch_bc_loss, make_bc_loss
    from topic_rl.data.buffers import SessionPartition
    from topic_rl.modules.policy import assign_weights

    if strategy.name != "topic":
        raise SystemExit(f"a {strategy.name} run: the merge exists only in topic runs")
    policy, module = strategy.policy.eval(), strategy._task_policy().eval()
    out = {}
    for index in range(1, strategy.sessions_done):
        session = stream.session(index)
        for task in session.new_tasks:
            slot = strategy.slots[task.name]
            view = SessionPartition(index, {task.name: session.partition.task_buffer(task.name)})
            torch.manual_seed(slot)
            data = [view.sample(batch_size) for _ in range(batches)]

            @torch.no_grad()
            def loss(m, data=data) -> float:
                return sum(batch_bc_loss(make_bc_loss(m), b).item() for b in data) / len(data)

            base, own, merged = strategy.w_base, strategy.graph.weights[slot], strategy.slot_weights[slot]

            row = {}
            with acting_as(strategy, base, slot).to_module(policy):
                row["plain"], row["prompts"] = loss(policy), loss(module)
            with acting_as(strategy, own, slot).to_module(policy):
                row["own"] = loss(module)
            with acting_as(strategy, merged, slot).to_module(policy):
                row["merged"] = loss(module)
            if not strategy.task_heads:
                with acting_as(strategy, strategy.current, slot).to_module(policy):
                    row["latest"] = loss(module)
            for a in SHARES:
                with acting_as(strategy, base + a * (own - base), slot).to_module(policy):
                    row[f"share_{a:.1f}"] = loss(module)
            if refit_steps:
                params = strategy.prompts.task_parameters(slot)
                kept = [p.detach().clone() for p in params]
                saved = {n: p.detach().clone() for n, p in policy.named_parameters()}
                assign_weights(policy, merged)
                for p in policy.parameters():
                    p.requires_grad_(False)
                for p in params:
                    p.requires_grad_(True)
                cfg = replace(strategy.session_cfg, steps=refit_steps, progress=False,
                              warmup_steps=min(strategy.session_cfg.warmup_steps, refit_steps // 5),
                              lr=refit_lr or strategy.session_cfg.lr)
                torch.manual_seed(0)
                BCTrainer(module.train(), cfg, params=params).fit(view)
                row["refit"] = loss(module.eval())
                with torch.no_grad():  # the run's own prompts and policy back
                    for p, value in zip(params, kept):
                        p.copy_(value)
                    for n, p in policy.named_parameters():
                        p.copy_(saved[n])
            out[task.name] = {k: round(v, 4) for k, v in row.items()}
            print(f"{task.name:18s} " + "  ".join(f"{k} {v:.3f}" for k, v in out[task.name].items()), flush=True)
    return out


def acting_as(strategy, weights, slot: int):
    """``weights`` acting with the templates prompt slot ``slot``'s task may choose (those
    seeded by its session's end, with own templates; ``weights`` as they are otherwise)."""
    return strategy._with_templates(weights, strategy.slot_templates[slot]) if strategy.slot_templates else weights


def _with_group(weights, source, group: str):
    """``weights`` with the parameters of ``SHARED_GROUPS[group]`` taken from ``source``
    (a template's own rows too: they are those of the task's own session either way)."""
    flat, other = weights.flatten_keys(".").clone(), source.flatten_keys(".")
    for name in flat.keys():
        if name.split(".")[3] in SHARED_GROUPS[group]:  # module.<head index>.module.<its parameter>...
            flat[name] = other[name].clone()
    return flat.unflatten_keys(".")


def heldout_samples(stream, task, session: int):
    """The samples of ``task``'s pool demos that its ``session`` did not draw (``None``
    where the pool holds only the shots), with the stream's own targets."""
    from topic_rl.data.buffers import TaskReplayBuffer, draw_shots, select_episodes
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.store import load_demos

    drawn = set(draw_shots(task.num_demos, stream.shots, stream.seed, session))
    rest = [e for e in range(task.num_demos) if e not in drawn]
    if not rest:
        return None
    demos = select_episodes(load_demos(demo_entry(task, stream.root)), rest)
    return TaskReplayBuffer(demos, horizon=stream.buffers.horizon, instruction=task.instruction_id,
                            action_dim=stream.buffers.action_dim, name=task.name,
                            keyframe_rule=task.keyframes)[:]


@torch.no_grad()
def keypose_fit(strategy, stream) -> dict[str, dict[str, dict[str, float]]]:
    """Per incremental task seen: ``{samples: {head: {fit, gripper}}}`` (module docstring)."""
    from topic_rl.modules.keypose_head import KeyPoseHead, pose_distance
    from topic_rl.modules.policy import split_at_head

    front, in_keys, head = split_at_head(strategy._task_policy().eval(), KeyPoseHead, "bench_merge --fit")
    policy = strategy.policy.eval()

    def fit(weights, samples) -> dict[str, float]:
        with weights.to_module(policy):
            td = front(samples.clone())
            pred = head(*(td.get(k) for k in in_keys))[..., 0, :]
        target = td.get("action_chunk")[..., 0, :].float()
        near = pose_distance(pred[..., :7], target[..., :7])[0] < FIT_POS
        grip = (pred[..., 7] > 0) == (target[..., 7] > 0)
        return {"fit": round((near & grip).float().mean().item(), 3), "gripper": round(grip.float().mean().item(), 3)}

    out = {}
    for index in range(1, strategy.sessions_done):
        session = stream.session(index)
        for task in session.new_tasks:
            slot = strategy.slots[task.name]

            own, merged = strategy.graph.weights[slot], strategy.slot_weights[slot]
            heads = {"own": own, "merged": merged}
            if not strategy.task_heads:
                heads["latest"] = strategy.current
                heads.update({f"latest+{g}": _with_group(strategy.current, merged, g) for g in SHARED_GROUPS})
            parts = {"shots": session.partition.task_buffer(task.name)[:],
                     "heldout": heldout_samples(stream, task, index)}
            out[task.name] = {label: {name: fit(acting_as(strategy, w, slot), samples) for name, w in heads.items()}
                              for label, samples in parts.items() if samples is not None}
            for label, rows in out[task.name].items():
                print(f"fit {task.name} {label}: " + "  ".join(f"{k} {v['fit']:.2f}/{v['gripper']:.2f}"
                                                              for k, v in rows.items()), flush=True)
    return out


def merge_success(strategy, evaluator, names: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Success of each incremental task (``names``: those only) over ``evaluator``'s episodes
    (``bench_stage2.run_evaluator``), acting with its prompts and its own ``W_j`` (``own``) or
    the head of its own session (``merged``), each with the templates it may choose; every
    other task as served."""
    seen = {name for name, slot in strategy.slots.items() if slot < len(strategy.slot_weights)}
    incremental = [t for t in evaluator.suite.tasks if t.split != "base" and t.name in seen]
    tasks = [t for t in incremental if not names or t.name in names]
    if names and len(tasks) != len(names):
        raise SystemExit(f"--tasks {','.join(names)}: the checkpoint's incremental tasks are "
                         f"{', '.join(t.name for t in incremental)}")

    out = {"own": {}, "merged": {}}
    for task in tasks:
        slot = strategy.slots[task.name]
        for label, head in (("own", strategy.graph.weights[slot]), ("merged", strategy.slot_weights[slot])):
            heads = [acting_as(strategy, head if s == slot else w, s) for s, w in enumerate(strategy.slot_weights)]
            rate = evaluator.evaluate(strategy.policy_with(heads), [task], identify=strategy.identify)[task.name]
            out[label][task.name] = round(float(rate.mean()), 4)
        print(f"success {task.name}: own {out['own'][task.name]}  merged {out['merged'][task.name]}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a topic run folder of recipes/fsail.py")
    parser.add_argument("--batches", type=int, default=4, help="batches of 256 per task")
    parser.add_argument("--refit-steps", type=int, default=0, help="re-train the prompts against the merge")
    parser.add_argument("--refit-lr", type=float, default=None, help="their lr (default: the session's)")
    parser.add_argument("--episodes", type=int, default=0,
                        help="also roll out each incremental task under own and merged (0: no rollouts)")
    parser.add_argument("--tasks", default=None, help="comma-separated incremental tasks to roll out (default: all)")
    parser.add_argument("--fit", action="store_true", help="also each head's key-pose fit on the shots and held-out demos")
    args = parser.parse_args()
    torch.set_num_threads(1)
    strategy, stream = load_run(args.run)
    if strategy.sessions_done < 2:
        raise SystemExit(f"{args.run}: its checkpoint has no incremental session yet")
    losses = merge_losses(strategy, stream, args.batches, refit_steps=args.refit_steps, refit_lr=args.refit_lr)
    ratio = sum(r["merged"] / r["own"] for r in losses.values()) / len(losses)
    out = {"run": str(args.run), "describe": strategy.describe(), "losses": losses,
           "merged_over_own": round(ratio, 3)}
    if args.refit_steps:
        out.update(refit_steps=args.refit_steps, refit_lr=args.refit_lr or strategy.session_cfg.lr,
                   refit_over_own=round(sum(r["refit"] / r["own"] for r in losses.values()) / len(losses), 3))
    if args.fit:
        from topic_rl.fsail.stream import FSAILStream

        fresh = FSAILStream(stream.suite, stream.shots, seed=stream.seed, horizon=stream.buffers.horizon,
                            wordings=stream.wordings, root=stream.root)  # merge_losses opened the first
        out["fit"] = keypose_fit(strategy, fresh)
    if args.episodes:
        out["success"] = merge_success(strategy, run_evaluator(args.run, args.episodes),
                                       args.tasks.split(",") if args.tasks else None)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
