"""TOPIC's own templates on the tiny suite's real demos, with the key-pose policy."""

import pytest
import torch

from topic_rl.continual import make_strategy
from topic_rl.continual.ces import ces_merge
from topic_rl.continual.trainer import BCConfig, batch_bc_loss, make_bc_loss
from topic_rl.data.buffers import ActionTargets
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.keypose_head import template_rows
from topic_rl.modules.policy import action_head, make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _strategy(suite, encoder, method="topic", **options):
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", positions="tcp", keypose_anchors="held",
                         keypose_templates="seeded")
    return make_strategy(method, policy, encoder, base=BCConfig(steps=20, batch_size=32, progress=False),
                         session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False),
                         stage2_steps=10, **options)


def _run(strategy, suite, cache):
    """Every session; per task 16 of its own samples, kept before its data is gone."""
    samples = {}
    for session in FSAILStream(suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1), root=cache):
        strategy.begin_session(session)
        strategy.fit(session)
        strategy.end_session(session)
        for task in session.new_tasks:
            samples[task.name] = session.partition.task_buffer(task.name)[:16].clone()
    return samples


def test_topic_own_templates_fit_the_new_task_and_leave_the_base_tasks_acting_as_the_merge(
        tiny_suite, demo_cache, encoder):
    strategy = _strategy(tiny_suite, encoder, refit_steps=30)
    samples = _run(strategy, tiny_suite, demo_cache)
    head = action_head(strategy.policy)
    sessions = strategy.template_session
    base, new = sessions == 0, sessions == 1
    assert base.any() and new.any() and not (sessions[head.template_used] < 0).any()
    assert torch.equal(strategy.slot_templates[strategy.slots["PushCube"]], base)  # what a base task may choose

    graph = strategy.graph
    merge = ces_merge(graph.weights[2], graph.weights[:2], graph.relations(2), strategy.w_base, 0.2, 0.8)
    served, merge_flat = strategy.current.flatten_keys("."), merge.flatten_keys(".")
    moved = 0
    for name, value in served.items():
        rows = template_rows(name, new, head.horizon)
        if rows is None:  # shared: the paper's merge, exactly
            assert torch.equal(value, merge_flat[name]), name
        else:  # the new task's templates are its own (fitted to the merge); the others merged
            assert torch.equal(value[~rows], merge_flat[name][~rows]), name
            moved += int(not torch.equal(value[rows], merge_flat[name][rows]))
    assert moved

    # a base task acts exactly as the paper's merge with the base session's templates
    policy = strategy.eval_policy()
    as_merge = strategy.policy_with(strategy._with_templates(merge, base))
    for task in ("PushCube", "PullCube"):
        out = policy(samples[task].clone())
        assert (out["task_index"] == strategy.slots[task]).all()
        assert torch.equal(out["action_chunk"], as_merge(samples[task].clone())["action_chunk"])

    # the new task's own templates fit it better than the merge alone does
    module, batch = strategy._task_policy().eval(), samples["PickCube"]

    @torch.no_grad()
    def loss(weights) -> float:
        with weights.to_module(strategy.policy):
            return batch_bc_loss(make_bc_loss(module), batch.clone()).item()

    merged_own = strategy._keep_own_templates(merge, graph.weights[2], 1)  # before its refit
    assert loss(strategy.current) < loss(merged_own)

    again = _strategy(tiny_suite, encoder, refit_steps=30)
    again.load_state_dict(strategy.state_dict())
    for td in samples.values():
        assert torch.equal(again.eval_policy()(td.clone())["action_chunk"], policy(td.clone())["action_chunk"])


def test_topic_without_own_templates_serves_the_papers_merge(tiny_suite, demo_cache, encoder):
    strategy = _strategy(tiny_suite, encoder, own_templates=False)
    _run(strategy, tiny_suite, demo_cache)
    graph = strategy.graph
    merge = ces_merge(graph.weights[2], graph.weights[:2], graph.relations(2), strategy.w_base, 0.2, 0.8)
    assert all(torch.equal(strategy.current[k], merge[k]) for k in merge.keys(True, True))
    assert "own_templates" not in strategy.describe()
    with pytest.raises(ValueError, match="method.options.refit_steps must be 0 or more"):
        _strategy(tiny_suite, encoder, refit_steps=-1)


@pytest.mark.parametrize("task_heads", [False, True])
def test_topic_base_tasks_after_session_0_act_with_w_base_not_their_stage_two_head(tiny_suite, demo_cache, encoder,
                                                                                  task_heads):
    strategy = _strategy(tiny_suite, encoder, task_heads=task_heads)
    session = next(iter(FSAILStream(tiny_suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1),
                                    root=demo_cache)))
    strategy.begin_session(session)
    strategy.fit(session)
    strategy.end_session(session)
    policy = strategy.eval_policy()
    for task in session.new_tasks:
        slot, obs = strategy.slots[task.name], session.partition.task_buffer(task.name)[:16]
        templates = strategy.slot_templates[slot]
        served = strategy.policy_with(strategy._with_templates(strategy.w_base, templates))
        stage2 = strategy.policy_with(strategy._with_templates(strategy.graph.weights[slot], templates))
        out = policy(obs.clone())
        assert (out["task_index"] == slot).all()  # its own prompts either way
        # one head (the paper's) or each task its own: a base task keeps what session 0 serves, W_base
        assert torch.equal(out["action_chunk"], served(obs.clone())["action_chunk"]), task.name
        # stage 2 moved the task's node W_i away from W_base: serving it would act differently
        assert not torch.equal(out["action_chunk"], stage2(obs.clone())["action_chunk"]), task.name


def test_bench_merge_fit_scores_each_head_on_shots_and_held_out_demos(tiny_suite, demo_cache, encoder):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "bench_merge.py"
    spec = importlib.util.spec_from_file_location("bench_merge", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    strategy = _strategy(tiny_suite, encoder, refit_steps=10)
    _run(strategy, tiny_suite, demo_cache)
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1), root=demo_cache)
    fit = bench.keypose_fit(strategy, stream)
    assert list(fit) == ["PickCube"] and set(fit["PickCube"]) == {"shots", "heldout"}  # a pool of 2, 1 shot
    for rows in fit["PickCube"].values():
        assert set(rows) == {"own", "merged", "latest", *(f"latest+{g}" for g in bench.SHARED_GROUPS)}
        assert all(0 <= r["fit"] <= r["gripper"] <= 1 for r in rows.values())
        # one incremental session: the latest head is its merge, whatever group is taken back from it
        assert all(r == rows["merged"] for name, r in rows.items() if name.startswith("latest"))
    # a group taken back replaces exactly its own parameters
    own, merged = strategy.graph.weights[strategy.slots["PickCube"]], strategy.slot_weights[strategy.slots["PickCube"]]
    mixed = bench._with_group(merged, own, "frame_pointer").flatten_keys(".")
    for name, value in mixed.items():
        source = own if name.split(".")[3] in bench.SHARED_GROUPS["frame_pointer"] else merged
        assert torch.equal(value, source.flatten_keys(".")[name]), name
    assert any(not torch.equal(mixed[n], merged.flatten_keys(".")[n]) for n in mixed.keys() if "frame_query" in n)
