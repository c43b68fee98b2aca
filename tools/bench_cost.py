"""Cost of each method against the plain policy (finetune): parameters, FLOPs, time (paper Table 7).

Every strategy is built at the recipes' policy size on a suite (real cached demos; the
recipes' key-pose policy, ``--action dense`` for the chunk head), runs a short session 0
(the base weights do not matter for cost), then session 1 with the recipe's
incremental-session settings, timed. Reported per method:

- ``deployed_params``: parameters of the policy that acts at test time (TOPIC: backbone,
  prompts of every seen task, prompt projection);
- ``stored_params``: what the method keeps beyond that (TOPIC: W_base and one W per graph
  node; lora: each task's folded weights; packnet: one owner per packed element; finetune:
  nothing);
- ``trained_params``: parameters session 1 updates (lora: the task's adapters and
  templates; packnet: the free elements and the task's template slots);
- ``flops_per_sample``: forward FLOPs of the deployed policy on one observation
  (``torch.utils.flop_counter``; matmuls and attention);
- ``session_s``: wall time of session 1 (fit + end of session: TOPIC's merge included),
  median over rounds; ``forward_ms``: one policy call on an evaluation-sized batch.

Rounds alternate the methods' order. Last line: JSON figures and each method / finetune ratio.

    python tools/bench_cost.py [--suite envs/mini.yaml] [--steps 150] [--rounds 2] [--methods finetune,topic,lora,packnet]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)


def _numel(params) -> int:
    return sum(p.numel() for p in {id(p): p for p in params}.values())


def _tensors(weights) -> int:
    return sum(int(sum(v.numel() for v in w.values(True, True))) for w in weights)


def _stored(strategy) -> int:
    if hasattr(strategy, "graph"):  # tsp, topic
        return _tensors([strategy.w_base, *strategy.graph.weights])
    if hasattr(strategy, "task_weights"):  # lora: one folded copy per incremental task
        return _tensors(strategy.task_weights[len(strategy.task_weights) - len(strategy.adapter_params):])
    if hasattr(strategy, "owner"):  # packnet
        return sum(o.numel() for o in strategy.owner.values())
    return 0


def _trained(strategy, method: str, session) -> int:
    """Parameters session 1 changes (measured before it runs where the method says so)."""
    if method in ("topic", "tsp"):  # one task's prompts and its W
        task = session.new_tasks[0].name
        return _numel(strategy.prompts.task_parameters(strategy.slots[task])) + _numel(strategy._weight_params())
    if method == "lora":
        return sum(strategy.adapter_params.values())
    return _numel(strategy.trainable(session))


def _flops(policy, td) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        policy(td.clone())
    return int(counter.get_total_flops())


def _forward_ms(policy, td, iters: int = 50) -> float:
    with torch.no_grad():
        policy(td.clone())
        t0 = time.perf_counter()
        for _ in range(iters):
            policy(td.clone())
    return 1000 * (time.perf_counter() - t0) / iters


def measure(method: str, suite, encoder, args) -> dict:
    from topic_rl.continual import make_strategy
    from topic_rl.continual.trainer import BCConfig
    from topic_rl.data.buffers import ActionTargets
    from topic_rl.fsail.stream import FSAILStream
    from topic_rl.modules.policy import make_policy

    torch.manual_seed(0)
    horizon = 1 if args.action == "keypose" else 8
    keypose = dict(positions="tcp") if args.action == "keypose" else {}
    policy = make_policy(suite.instructions, encoder, (), action_dim=suite.action_dim, horizon=horizon,
                         width=args.width, depth=args.depth, action=args.action, **keypose)
    options = {"stage2_steps": args.base_steps} if method in ("topic", "tsp") else {}
    strategy = make_strategy(method, policy, encoder,
                             base=BCConfig(steps=args.base_steps, batch_size=64, progress=False),
                             session=BCConfig(steps=args.steps, batch_size=64, lr=3e-4, warmup_steps=20,
                                              progress=False), **options)
    targets = ActionTargets(args.action, horizon)
    stream = FSAILStream(suite, args.shots, seed=0, horizon=targets, memory_per_task=strategy.memory_per_task,
                         access=strategy.access)
    session, trained = None, None
    for t in range(2):
        session = stream.session(t)
        strategy.begin_session(session)
        if t == 1 and method == "packnet":  # the free elements and the new task's template slots
            trained = sum(int((o == -1).sum()) for o in strategy.owner.values()) + sum(
                int(strategy._rows.sum()) * strategy.policy.get_parameter(n)[0].numel()
                for n in strategy.template_names)
        elif t == 1 and method not in ("topic", "tsp", "lora"):
            trained = _trained(strategy, method, session)
        tic = time.perf_counter()
        strategy.fit(session)
        strategy.end_session(session)
        session_s = time.perf_counter() - tic
    if trained is None:
        trained = _trained(strategy, method, session)
    deployed = strategy.eval_policy()
    td = session.partition.sample(args.eval_batch).tensordicts[0][: args.eval_batch]
    return {"deployed_params": _numel(deployed.parameters()), "stored_params": _stored(strategy),
            "trained_params": int(trained), "flops_per_sample": _flops(deployed, td[:1]),
            "session_s": session_s, "forward_ms": _forward_ms(deployed, td)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default="envs/mini.yaml")
    parser.add_argument("--shots", type=int, default=5)
    parser.add_argument("--steps", type=int, default=150, help="BC steps of session 1 (the demo's)")
    parser.add_argument("--methods", default="finetune,topic,lora,packnet", help="comma-separated; finetune first")
    parser.add_argument("--action", default="keypose", choices=("keypose", "dense"))
    parser.add_argument("--base-steps", type=int, default=20, help="session 0 steps (cost only)")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--depth", type=int, default=3)
    parser.add_argument("--eval-batch", type=int, default=2, help="envs per policy call (the evaluator's)")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from topic_rl.envs import load_suite
    from topic_rl.modules.text import FrozenTextEncoder

    suite = load_suite(args.suite)
    encoder = FrozenTextEncoder()
    methods = args.methods.split(",")
    if methods[0] != "finetune":
        parser.error(f"--methods must start with finetune (the ratios' baseline), got {args.methods!r}")
    runs: dict[str, list[dict]] = {m: [] for m in methods}
    for r in range(args.rounds):
        for method in (methods if r % 2 == 0 else methods[::-1]):
            runs[method].append(measure(method, suite, encoder, args))
            m = runs[method][-1]
            print(f"round {r} {method}: session 1 {m['session_s']:.1f} s, forward {m['forward_ms']:.2f} ms, "
                  f"deployed {m['deployed_params']} params, trained {m['trained_params']}")
    out = {"suite": suite.name, "shots": args.shots, "session_steps": args.steps, "action": args.action}
    for method, rows in runs.items():
        first = rows[0]
        out[method] = {k: first[k] for k in ("deployed_params", "stored_params", "trained_params",
                                             "flops_per_sample")}
        out[method]["session_s"] = round(statistics.median(r["session_s"] for r in rows), 2)
        out[method]["forward_ms"] = round(statistics.median(r["forward_ms"] for r in rows), 3)
    ft = out["finetune"]
    out["ratio"] = {m: {k: round(out[m][k] / ft[k], 3) for k in ("deployed_params", "trained_params",
                                                                 "flops_per_sample", "session_s", "forward_ms")}
                    for m in methods[1:]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
