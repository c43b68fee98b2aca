"""The frozen reference on the tiny suite's real demos, with the key-pose policy."""

import pytest
import torch

from topic_rl.continual import make_strategy
from topic_rl.continual.trainer import BCConfig
from topic_rl.data.buffers import ActionTargets
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.policy import action_head, make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _run(method, suite, cache, encoder):
    """Session by session: (session, the policy's state after it, its key poses on the new tasks'
    first samples)."""
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", positions="tcp")
    strategy = make_strategy(method, policy, encoder, base=BCConfig(steps=20, batch_size=32, progress=False),
                             session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False))
    stream = FSAILStream(suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1), root=cache)
    for session in stream:
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
        obs = {t.name: session.partition.task_buffer(t.name)[:8].clone() for t in session.new_tasks}
        state = {k: v.clone() for k, v in strategy.policy.state_dict().items() if torch.is_tensor(v)}
        yield strategy, session, state, obs


def test_frozen_acts_as_the_base_policy_after_every_session(tiny_suite, demo_cache, encoder):
    runs = list(_run("frozen", tiny_suite, demo_cache, encoder))
    (strategy, _, base_state, base_obs), (_, _, state, new_obs) = runs
    assert strategy.describe()["reference"]
    # after the incremental session every weight, and which templates are candidates, are the
    # base session's: no template was seeded for the new task
    for key, value in base_state.items():
        if key in state and state[key].shape == value.shape:
            assert torch.equal(state[key], value), key
    assert torch.equal(action_head(strategy.policy).template_used, base_state[next(
        k for k in base_state if k.endswith("template_used"))])
    # and it reads the new task's observations (its state entries were registered)
    (task, obs), = new_obs.items()
    assert strategy.eval_policy()(obs.clone())["action_chunk"].shape == (8, 1, 8)
    # finetune, the same stream, does train and seed in session 1
    (ft, _, ft_base, _), (_, _, ft_state, _) = list(_run("finetune", tiny_suite, demo_cache, encoder))
    used = next(k for k in ft_base if k.endswith("template_used"))
    assert ft_state[used].sum() > ft_base[used].sum()
    assert torch.equal(ft_base[used], base_state[used])  # the same base session
