"""Training throughput: the TensorDict policy + torchrl BCLoss against a plain PyTorch loop.

Same model, same fixed batch (mini base session, 3 tasks), same AdamW step; the plain loop
calls the policy's nn.Modules on tensors and computes the masked L1 loss by hand. Rounds
alternate. Last line: JSON figures (samples/s and the ratio).

    python tools/bench_train.py [--suite envs/mini.yaml] [--batch 256] [--iters 30]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import topic_rl  # noqa: F401


def plain_loss(policy, td) -> torch.Tensor:
    table, lang_proj, tokenizer, mvte, head = (m.module for m in policy.module)
    lang, lang_mask = lang_proj(*table(td["instruction"]))
    obs, obs_mask = tokenizer(td["observation"])
    x, mask, _ = mvte(lang, lang_mask, obs, obs_mask)
    pred = head(x, mask)
    keep = ~td["action_is_pad"]
    return (pred - td["action_chunk"]).abs()[keep].mean()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default="envs/mini.yaml")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from topic_rl.continual.trainer import BCConfig, BCTrainer
    from topic_rl.data.buffers import build_session_buffers
    from topic_rl.envs import load_suite
    from topic_rl.modules.policy import make_policy
    from topic_rl.modules.text import FrozenTextEncoder

    suite = load_suite(args.suite)
    part = build_session_buffers(suite, shots=1, horizon=8, seed=0).partition(0)
    batch = part.sample(args.batch)
    parts = [td.clone() for td in batch.tensordicts]
    entries = {k for td in parts for k in td["observation"].keys(True, True)}
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, FrozenTextEncoder(), entries, action_dim=7, horizon=8)
    trainer = BCTrainer(policy, BCConfig(progress=False))

    def run(loss_fn) -> float:
        t0 = time.perf_counter()
        for _ in range(args.iters):
            loss = sum(loss_fn(td) for td in parts) / len(parts)
            trainer.optim.zero_grad(set_to_none=True)
            loss.backward()
            trainer.optim.step()
        return args.iters * sum(len(td) for td in parts) / (time.perf_counter() - t0)

    def tensordict_loss(td):
        return trainer.loss(td)["loss_bc"]

    run(tensordict_loss), run(lambda td: plain_loss(policy, td))  # warm-up
    ours, plain = [], []
    for _ in range(args.rounds):
        ours.append(run(tensordict_loss))
        plain.append(run(lambda td: plain_loss(policy, td)))
        print(f"tensordict+BCLoss {ours[-1]:.0f} samples/s   plain {plain[-1]:.0f} samples/s")
    o, p = statistics.median(ours), statistics.median(plain)
    print(json.dumps({"suite": suite.name, "batch": sum(len(td) for td in parts),
                      "tensordict_samples_per_s": round(o, 1), "plain_samples_per_s": round(p, 1),
                      "ratio": round(o / p, 3)}))


if __name__ == "__main__":
    main()
