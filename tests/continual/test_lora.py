"""The TAIL-style ``lora`` strategy on the tiny suite's real demos, with the key-pose policy."""

import pytest
import torch

from topic_rl.continual import make_strategy
from topic_rl.continual.lora import lora_param_count, lora_targets
from topic_rl.continual.trainer import BCConfig
from topic_rl.data.buffers import ActionTargets
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.keypose_head import KEYPOSE_TEMPLATE_PARAMS
from topic_rl.modules.policy import action_head, make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _strategy(suite, encoder, **options):
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", positions="tcp", keypose_anchors="held",
                         keypose_templates="seeded")
    return make_strategy("lora", policy, encoder, base=BCConfig(steps=20, batch_size=32, progress=False),
                         session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False), **options)


def _stream(suite, cache):
    return FSAILStream(suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1), root=cache)


def test_lora_adapts_the_new_task_and_leaves_every_other_task_bit_identical(tiny_suite, demo_cache, encoder):
    strategy = _strategy(tiny_suite, encoder, rank=4)
    obs = {}
    for session in _stream(tiny_suite, demo_cache):
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
        for task in session.new_tasks:
            obs[task.name] = session.partition.task_buffer(task.name)[:16].clone()
        if session.index == 0:
            frozen = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
            used = action_head(strategy.policy).template_used.clone()
            before = {t: strategy.eval_policy()(td.clone())["action_chunk"] for t, td in obs.items()}
            plain = {t: strategy.policy(td.clone())["action_chunk"] for t, td in obs.items()}
    # session 0 acts with the base policy itself
    assert all(torch.equal(before[t], plain[t]) for t in before)
    policy = strategy.eval_policy()
    for task in ("PushCube", "PullCube"):  # the base tasks: found from the instruction, bit-identical
        out = policy(obs[task].clone())
        assert (out["task_index"] == strategy.slots[task]).all()
        assert torch.equal(out["action_chunk"], before[task])
    # the base policy's own parameters never moved (but for the templates seeded for the new
    # task's key poses, in slots no base task was given); the new task acts with its own weights
    changed = [k for k, p in strategy.policy.named_parameters() if not torch.equal(frozen[k], p)]
    assert changed and all(k in strategy.template_names for k in changed)
    params = dict(strategy.policy.named_parameters())
    assert all(torch.equal(frozen[k][used], params[k][used]) for k in changed)
    new = policy(obs["PickCube"].clone())
    assert (new["task_index"] == strategy.slots["PickCube"]).all()
    assert not torch.equal(new["action_chunk"], strategy.policy(obs["PickCube"].clone())["action_chunk"])
    mine, base = strategy.task_weights[strategy.slots["PickCube"]], strategy.task_weights[strategy.slots["PushCube"]]
    changed = [k for k in base.keys(True, True) if not torch.equal(mine[k], base[k])]
    assert any("linear1" in ".".join(k) for k in changed)  # the MVTE's feed-forward layers were adapted
    # each folded update has rank <= r
    for k in changed:
        if k[-1] == "weight":
            assert torch.linalg.matrix_rank(mine[k] - base[k]) <= 4
    # parameters per task: the adapters plus the trained templates
    head = action_head(strategy.policy)
    expected = lora_param_count(strategy.policy, strategy.target_modules, 4) + sum(
        getattr(head, n).numel() for n in KEYPOSE_TEMPLATE_PARAMS)
    assert strategy.extras()["adapter_params"] == {"PickCube": expected}
    # a resumed strategy acts the same
    again = _strategy(tiny_suite, encoder, rank=4)
    again.load_state_dict(strategy.state_dict())
    assert torch.equal(again.eval_policy()(obs["PickCube"].clone())["action_chunk"], new["action_chunk"])


def test_lora_targets_and_bad_options(tiny_suite, encoder):
    strategy = _strategy(tiny_suite, encoder)
    names = lora_targets(strategy.policy, "mvte+head")
    assert any(n.endswith("linear1") for n in names) and any(n.endswith("proto_logits") for n in names)
    assert not any(n.endswith("out_proj") for n in names)  # MultiheadAttention calls it functionally
    assert set(lora_targets(strategy.policy, "head")) < set(names) < set(lora_targets(strategy.policy, "all"))
    with pytest.raises(ValueError, match="method.options.targets must be one of"):
        _strategy(tiny_suite, encoder, targets="everything")
    with pytest.raises(ValueError, match="method.options.rank must be positive"):
        _strategy(tiny_suite, encoder, rank=0)
