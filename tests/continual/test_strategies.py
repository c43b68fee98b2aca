import pytest
import torch

from topic_rl.continual import MixedSource, make_strategy
from topic_rl.continual.trainer import BCConfig, batch_bc_loss, make_bc_loss
from topic_rl.envs.factory import make_env
from topic_rl.fsail.evaluator import EvalConfig, Evaluator
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.policy import action_head, make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _strategy(method, suite, encoder, **options):
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=4, width=32, depth=1)
    return make_strategy(method, policy, encoder, base=BCConfig(steps=30, batch_size=32, progress=False),
                         session=BCConfig(steps=30, batch_size=16, warmup_steps=5, progress=False), **options)


def _sessions(strategy, suite, cache):
    stream = FSAILStream(suite, shots=1, seed=0, horizon=4, memory_per_task=strategy.memory_per_task,
                         access=strategy.access, root=cache)
    for session in stream:
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
        yield session


def test_sprompts_key_picks_the_right_session_on_held_out_observations(tiny_suite, demo_cache, encoder):
    strategy = _strategy("sprompts", tiny_suite, encoder)
    for session in _sessions(strategy, tiny_suite, demo_cache):
        if session.index == 0:
            frozen = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
    policy = strategy.eval_policy()
    for task, expected in (("PushCube", 0), ("PullCube", 0), ("PickCube", 1)):
        env = make_env(tiny_suite.task(task), tiny_suite)
        # evaluation seeds: never in any demo
        obs = torch.stack([_reset(env, s) for s in range(1_000_000, 1_000_004)])
        env.close()
        assert (policy.select(obs) == expected).all(), task
        out = policy(obs.clone())
        assert out["action_chunk"].shape == (4, 4, 7)
    # the base backbone and head stayed frozen through session 1
    assert all(torch.equal(frozen[k], p) for k, p in strategy.policy.named_parameters())
    prompted = strategy.eval_policy().prompted(0)
    assert not torch.allclose(prompted(obs.clone())["action_chunk"], strategy.policy(obs.clone())["action_chunk"])


def _reset(env, seed):
    from tensordict import TensorDict

    return env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, batch_size=[]))


@pytest.mark.parametrize("fraction, current_share", [(0.25, 0.75), (None, 1 / 3)])
def test_replay_mixes_memory_into_every_batch_by_its_fraction(tiny_suite, demo_cache, encoder, fraction,
                                                              current_share):
    strategy = _strategy("replay", tiny_suite, encoder, memory_per_task=1, replay_fraction=fraction)
    sessions = list(_sessions(strategy, tiny_suite, demo_cache))
    assert sessions[-1].memory.num_episodes() == {"PushCube": 1, "PullCube": 1}
    source = strategy.training_source(sessions[-1])
    assert isinstance(source, MixedSource)
    batch = source.sample(24)
    ids = {tiny_suite.task(n).instruction_id: n for n in ("PickCube", "PushCube", "PullCube")}
    parts = {ids[int(td["instruction"][0])]: td for td in batch.tensordicts}
    assert sorted(parts) == sorted(ids.values())  # the current task and both remembered ones
    # samples and loss weights follow the fraction (None: every seen task weighs the same)
    weights = {n: float(td["loss_weight"][0]) for n, td in parts.items()}
    assert weights["PickCube"] == pytest.approx(current_share)
    assert weights["PushCube"] == weights["PullCube"] == pytest.approx((1 - current_share) / 2)
    assert parts["PickCube"].numel() == round(24 * current_share)
    assert parts["PushCube"].numel() == parts["PullCube"].numel() == round(24 * (1 - current_share)) // 2
    # and the BC loss is that weighted mean of the tasks' losses
    loss = make_bc_loss(strategy.policy)
    expected = sum(weights[n] * loss(td)["loss_bc"] for n, td in parts.items())
    torch.testing.assert_close(batch_bc_loss(loss, batch), expected)


def test_ewc_holds_important_parameters_nearer_the_anchor_than_finetune(tiny_suite, demo_cache, encoder):
    final, anchors = {}, {}
    for method, options in (("finetune", {}), ("ewc", {"ewc_weight": 100.0})):
        strategy = _strategy(method, tiny_suite, encoder, **options)
        for session in _sessions(strategy, tiny_suite, demo_cache):
            if session.index == 0:
                anchors[method] = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
        final[method] = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
    fisher = strategy.ewc.fisher  # the importance the ewc run accumulated
    assert all(torch.equal(anchors["ewc"][k], anchors["finetune"][k]) for k in fisher)

    def distance(method, weighted):
        return sum(((fisher[k] if weighted else 1) * (final[method][k] - anchors[method][k]) ** 2).sum().item()
                   for k in fisher)
    assert distance("ewc", weighted=True) < 0.3 * distance("finetune", weighted=True)
    assert distance("ewc", weighted=False) < distance("finetune", weighted=False)


def test_topic_graph_merge_and_state_roundtrip(tiny_suite, demo_cache, encoder):
    from topic_rl.continual.ces import ces_merge

    strategy = _strategy("topic", tiny_suite, encoder, stage2_steps=10)
    for session in _sessions(strategy, tiny_suite, demo_cache):
        if session.index == 0:
            assert strategy.graph.names == ["PushCube", "PullCube"]  # stage 2: one node per base task
            backbone = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
            batch = session.partition.sample(8)
    graph = strategy.graph
    assert graph.names == ["PushCube", "PullCube", "PickCube"]
    hand = ces_merge(graph.weights[2], graph.weights[:2], graph.relations(2), strategy.w_base, 0.2, 0.8)
    assert all(torch.equal(strategy.current[k], hand[k]) for k in hand.keys(True, True))
    assert all(torch.equal(backbone[k], p) for k, p in strategy.policy.named_parameters())  # R frozen
    base_head, merged_head = action_head(strategy.policy), action_head(strategy.eval_policy())
    assert not torch.equal(base_head.action_scale, torch.ones_like(base_head.action_scale))  # fitted
    assert torch.equal(merged_head.action_loc, base_head.action_loc)  # CES merges weights only
    assert torch.equal(merged_head.action_scale, base_head.action_scale)

    obs = batch.tensordicts[0].clone()
    out = strategy.eval_policy()(obs.clone())
    assert (out["task_index"] == strategy.slots["PushCube"]).all()  # found from the instruction
    again = _strategy("topic", tiny_suite, encoder, stage2_steps=10)
    again.load_state_dict(strategy.state_dict())
    assert torch.equal(again.eval_policy()(obs.clone())["action_chunk"], out["action_chunk"])
    assert again.graph.names == graph.names


def test_tsp_uses_the_newest_head_without_merging(tiny_suite, demo_cache, encoder):
    strategy = _strategy("tsp", tiny_suite, encoder, stage2_steps=10)
    for _ in _sessions(strategy, tiny_suite, demo_cache):
        pass
    assert all(torch.equal(strategy.current[k], strategy.graph.weights[-1][k])
               for k in strategy.current.keys(True, True))


def test_topic_task_heads_keep_each_tasks_policy_after_its_session(tiny_suite, demo_cache, encoder):
    strategy = _strategy("topic", tiny_suite, encoder, stage2_steps=10, task_heads=True)
    for session in _sessions(strategy, tiny_suite, demo_cache):
        if session.index == 0:
            base_obs = session.partition.sample(8).tensordicts[0].clone()
            after_base = strategy.eval_policy()(base_obs.clone())["action_chunk"]
        else:
            new_obs = session.partition.sample(8).tensordicts[0].clone()
    assert len(strategy.slot_weights) == len(strategy.graph) == 3
    policy = strategy.eval_policy()
    # a base task still acts with W_base, as session 0 served it: its actions did not change in session 1
    assert torch.equal(policy(base_obs.clone())["action_chunk"], after_base)
    plain = strategy.policy_with(strategy.w_base)
    assert torch.equal(plain(base_obs.clone())["action_chunk"], after_base)
    assert strategy.describe()["base_task_head"] == "w_base"
    # the new task acts with the CES merge, as the shared head would
    shared = strategy.policy_with(strategy.current)
    assert torch.equal(policy(new_obs.clone())["action_chunk"], shared(new_obs.clone())["action_chunk"])
    assert not torch.equal(policy(base_obs.clone())["action_chunk"], shared(base_obs.clone())["action_chunk"])
    again = _strategy("topic", tiny_suite, encoder, stage2_steps=10, task_heads=True)
    again.load_state_dict(strategy.state_dict())
    assert torch.equal(again.eval_policy()(base_obs.clone())["action_chunk"], after_base)


def test_topic_refuses_a_removed_or_unknown_task_heads_value_by_name(tiny_suite, encoder):
    # "incremental" (each new task's own head, the base tasks sharing one) measured no gain
    with pytest.raises(ValueError, match="task_heads=incremental was removed.*gripper-weight.md"):
        _strategy("topic", tiny_suite, encoder, task_heads="incremental")
    with pytest.raises(ValueError, match="method.options.task_heads must be one of"):
        _strategy("topic", tiny_suite, encoder, task_heads="base")


def test_topic_weight_scope_head_and_last_block_trains_and_merges_the_block(tiny_suite, demo_cache, encoder):
    from tensordict import TensorDict

    from topic_rl.continual.ces import ces_merge
    from topic_rl.modules.policy import PerTaskWeights, policy_weight_names

    strategy = _strategy("topic", tiny_suite, encoder, stage2_steps=10, weight_scope="head+last_block")
    for session in _sessions(strategy, tiny_suite, demo_cache):
        if session.index == 0:
            start = {k: p.detach().clone() for k, p in strategy.policy.named_parameters()}
            obs = session.partition.sample(8).tensordicts[0].clone()
    block = [n for n in strategy.weight_names if ".encoder.layers." in n]
    assert block
    graph, base = strategy.graph, strategy.w_base.flatten_keys(".")
    for node in graph.weights:  # every task trained its own copy of the last block
        assert any(not torch.equal(node.flatten_keys(".")[n], base[n]) for n in block)
    # the policy itself keeps R and W_base: task weights live in the graph
    assert all(torch.equal(start[k], p) for k, p in strategy.policy.named_parameters())
    hand = ces_merge(graph.weights[2], graph.weights[:2], graph.relations(2), strategy.w_base, 0.2, 0.8)
    assert set(hand.flatten_keys(".").keys()) == set(strategy.weight_names)
    assert all(torch.equal(strategy.current[k], hand[k]) for k in hand.keys(True, True))
    # the merged block acts: swapping in the merged head alone gives other actions
    out = strategy.eval_policy()(obs.clone())["action_chunk"]
    head = set(policy_weight_names(strategy.policy, "head"))
    head_only = TensorDict({n: v for n, v in strategy.current.flatten_keys(".").items() if n in head},
                           []).unflatten_keys(".")
    head_out = PerTaskWeights(strategy._task_policy(), strategy.policy, head_only)(obs.clone())["action_chunk"]
    assert not torch.allclose(out, head_out)
    again = _strategy("topic", tiny_suite, encoder, stage2_steps=10, weight_scope="head+last_block")
    again.load_state_dict(strategy.state_dict())
    assert torch.equal(again.eval_policy()(obs.clone())["action_chunk"], out)


@pytest.mark.parametrize("option", ["prompt_attention", "prompt_gate"])
def test_tsp_refuses_the_removed_gated_read_only_prompts_by_name(tiny_suite, encoder, option):
    with pytest.raises(ValueError, match=f"{option} was removed.*refit-steps.md"):
        _strategy("tsp", tiny_suite, encoder, **{option: {"prompt_attention": "read_only", "prompt_gate": True}[option]})
    # an older run folder's config names the old default, which is today's behaviour: it still loads
    old_default = {"prompt_attention": "full", "prompt_gate": False}[option]
    assert _strategy("tsp", tiny_suite, encoder, **{option: old_default}).describe() == \
        _strategy("tsp", tiny_suite, encoder).describe()


def test_tsp_refuses_the_removed_base_prompts_by_name(tiny_suite, encoder):
    with pytest.raises(ValueError, match="base_prompts was removed.*weight-scope.md"):
        _strategy("tsp", tiny_suite, encoder, base_prompts=True)
    # an older run folder's config names the old default (false), today's behaviour: it still loads
    assert _strategy("topic", tiny_suite, encoder, base_prompts=False).describe() == \
        _strategy("topic", tiny_suite, encoder).describe()


def test_bench_stage2_losses_cover_the_shared_merged_head_and_leave_prompts_untouched(tiny_suite, demo_cache,
                                                                                     encoder):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "bench_stage2.py"
    spec = importlib.util.spec_from_file_location("bench_stage2", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    strategy = _strategy("topic", tiny_suite, encoder, stage2_steps=10)
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache)
    for session in stream:
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
    prompts = [p.detach().clone() for p in strategy.prompts.table.slots]
    fresh_stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache)  # as the tool opens it
    losses = bench.stage2_losses(strategy, fresh_stream, batches=1, batch_size=32)
    assert list(losses) == ["PushCube", "PullCube"]  # the base tasks
    for row in losses.values():
        assert set(row) == {"plain", "prompts", "fresh", "own", "shared"}  # one shared head after session 1
        assert row["plain"] != row["prompts"]  # the prompts reach the frozen encoder
    assert all(torch.equal(a, b) for a, b in zip(prompts, strategy.prompts.table.slots))
    # --episodes: every base task rolled out under its own stage-2 head and under W_base, on real envs
    evaluator = Evaluator(tiny_suite, EvalConfig(episodes=1, repeats=1, num_workers=1, progress=False))
    success = bench.stage2_success(strategy, evaluator)
    assert set(success) == {"own", "prompts"}
    assert all(list(rates) == ["PushCube", "PullCube"] and all(0 <= r <= 1 for r in rates.values())
               for rates in success.values())
    assert all(torch.equal(a, b) for a, b in zip(prompts, strategy.prompts.table.slots))


def test_bench_merge_places_the_merge_on_the_line_from_the_base_head_and_leaves_the_run_untouched(
        tiny_suite, demo_cache, encoder):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "bench_merge.py"
    spec = importlib.util.spec_from_file_location("bench_merge", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    strategy = _strategy("topic", tiny_suite, encoder, stage2_steps=10)
    for _ in _sessions(strategy, tiny_suite, demo_cache):
        pass
    obs = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache).session(1).partition.sample(8)
    obs = obs.tensordicts[0]
    before = strategy.eval_policy()(obs.clone())["action_chunk"]
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache)  # as the tool opens it
    losses = bench.merge_losses(strategy, stream, batches=1, batch_size=32, refit_steps=10, refit_lr=1e-2)
    row = losses["PickCube"]  # the incremental task
    assert row["share_0.0"] == pytest.approx(row["prompts"], rel=1e-4)  # the line starts at W_base
    assert row["share_1.0"] == pytest.approx(row["own"], rel=1e-4)      # and ends at W_j
    assert row["own"] < row["prompts"]  # the session trained its head
    assert row["refit"] < row["merged"]  # prompts fitted to the merge lower its loss
    # the run itself is unchanged: same policy, same prompts
    assert torch.equal(strategy.eval_policy()(obs.clone())["action_chunk"], before)
    # --episodes: the incremental task rolled out under its own W_j and its served merge, on real envs
    evaluator = Evaluator(tiny_suite, EvalConfig(episodes=1, repeats=1, num_workers=1, progress=False))
    success = bench.merge_success(strategy, evaluator, ["PickCube"])
    assert set(success) == {"own", "merged"} and all(list(r) == ["PickCube"] for r in success.values())
    assert all(0 <= r["PickCube"] <= 1 for r in success.values())
    assert torch.equal(strategy.eval_policy()(obs.clone())["action_chunk"], before)
    with pytest.raises(SystemExit, match="the checkpoint's incremental tasks are PickCube"):
        bench.merge_success(strategy, evaluator, ["PushCube"])  # a base task is no incremental one


@pytest.mark.parametrize("method, options, message", [
    ("sprompts", {"keys_per_session": 0}, "method.options.keys_per_session must be positive"),
    ("ewc", {"fisher_batches": 0}, "method.options.fisher_batches must be positive"),
    ("topic", {"stage2_steps": 0}, "method.options.stage2_steps must be positive"),
    ("replay", {"replay_fraction": 1.0}, "method.options.replay_fraction must be in"),
])
def test_bad_options_are_refused_when_the_strategy_is_built(tiny_suite, encoder, method, options, message):
    with pytest.raises(ValueError, match=message):
        _strategy(method, tiny_suite, encoder, **options)
    with pytest.raises(TypeError, match=rf"no option\(s\) \['lambda3'\].*recipes/config/method/{method}.yaml"):
        _strategy(method, tiny_suite, encoder, lambda3=0.5)
