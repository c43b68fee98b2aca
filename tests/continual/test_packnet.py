"""PackNet on the tiny suite's real demos, with the key-pose policy."""

import pytest
import torch

from topic_rl.continual import make_strategy
from topic_rl.continual.packnet import FREE
from topic_rl.continual.trainer import BCConfig
from topic_rl.data.buffers import ActionTargets
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _strategy(suite, encoder, **options):
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", positions="tcp", keypose_anchors="held",
                         keypose_templates="seeded")
    return make_strategy("packnet", policy, encoder, base=BCConfig(steps=20, batch_size=32, progress=False),
                         session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False), **options)


def test_packnet_masks_are_disjoint_and_old_tasks_keep_their_outputs(tiny_suite, demo_cache, encoder):
    strategy = _strategy(tiny_suite, encoder, prune_fraction=0.5, retrain_steps=5)
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1),
                         root=demo_cache)
    obs = {}
    for session in stream:
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
        for task in session.new_tasks:
            obs[task.name] = session.partition.task_buffer(task.name)[:16].clone()
        if session.index == 0:
            owner0 = {n: o.clone() for n, o in strategy.owner.items()}
            before = {t: strategy.eval_policy()(td.clone())["action_chunk"] for t, td in obs.items()}
    owned = torch.cat([o.flatten() for o in strategy.owner.values()])
    n0, n1, free = (owned == 0).sum(), (owned == 1).sum(), (owned == FREE).sum()
    # the base set keeps half, session 1 half of what was left; the masks cover disjoint elements
    assert n0 == pytest.approx(owned.numel() / 2, rel=0.02) and n1 == pytest.approx(owned.numel() / 4, rel=0.05)
    assert n0 + n1 + free == owned.numel()
    m0, m1 = strategy.masks(0), strategy.masks(1)
    assert all(not (m0[n] & ~m1[n]).any() for n in m0)  # session 1 acts with session 0's elements too
    assert all(torch.equal(owner0[n] == 0, strategy.owner[n] == 0) for n in owner0)  # never re-assigned
    params = dict(strategy.policy.named_parameters())
    assert all((params[n][strategy.owner[n] == FREE] == 0).all() for n in strategy.names)  # pruned: zero
    policy = strategy.eval_policy()
    for task in ("PushCube", "PullCube"):  # the base tasks, found from the instruction: bit-identical
        out = policy(obs[task].clone())
        assert (out["task_index"] == strategy.slots[task]).all()
        assert torch.equal(out["action_chunk"], before[task])
    assert strategy.extras()["packnet_elements"] == {"0": int(n0), "1": int(n1), "free": int(free)}
    again = _strategy(tiny_suite, encoder, prune_fraction=0.5, retrain_steps=5)
    again.load_state_dict(strategy.state_dict())
    new = policy(obs["PickCube"].clone())["action_chunk"]
    assert torch.equal(again.eval_policy()(obs["PickCube"].clone())["action_chunk"], new)


@pytest.mark.parametrize("options, message", [({"prune_fraction": 1.0}, "prune_fraction must be in"),
                                              ({"retrain_steps": 0}, "retrain_steps must be positive")])
def test_packnet_bad_options(tiny_suite, encoder, options, message):
    with pytest.raises(ValueError, match=message):
        _strategy(tiny_suite, encoder, **options)
