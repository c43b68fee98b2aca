import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from topic_rl.envs import load_suite
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder
from topic_rl.modules.tsp import (
    InstructionTaskLookup,
    PromptFusion,
    PromptProjection,
    TaskSpecificPrompts,
    add_task_prompts,
)

INSTRUCTIONS = ["push the cube to the goal", "pick up the cube", "stack the red cube"]


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _batch(b=4, instruction=0):
    obs = TensorDict({"agent": {"qpos": torch.randn(b, 9)}, "extra": {"tcp_pose": torch.randn(b, 7)}}, [b])
    return TensorDict({"observation": obs, "instruction": torch.full((b,), instruction)}, [b])


def _tsp_policy(encoder, projection="avg"):
    torch.manual_seed(0)
    policy = make_policy(INSTRUCTIONS, encoder, [("agent", "qpos"), ("extra", "tcp_pose")], action_dim=7,
                         horizon=4, width=32, depth=1)
    lookup = InstructionTaskLookup(INSTRUCTIONS, encoder)
    prompts = TaskSpecificPrompts(num_prompts=5, width=32)
    for task in range(3):
        lookup.register(prompts.add_task(), [task])
    fusion = PromptFusion(32, 5, projection)
    return policy, add_task_prompts(policy, lookup, prompts, fusion), prompts


def test_prompts_change_the_output_and_removing_them_gives_the_plain_policy(encoder):
    policy, tsp_policy, prompts = _tsp_policy(encoder)
    batch = _batch()
    plain = policy(batch.clone())["action_chunk"]
    out = tsp_policy(batch.clone())
    assert out["prompts"].shape == (4, 5, 32) and out["features", "prompts"].shape == (4, 5, 32)
    assert (out["task_index"] == 0).all()
    assert not torch.allclose(out["action_chunk"], plain)
    with torch.no_grad():  # another task's prompts give another action
        prompts.task_parameters(0)[0].add_(1.0)
    assert not torch.allclose(tsp_policy(batch.clone())["action_chunk"], out["action_chunk"])
    # without the TSP modules the shared parameters give exactly the plain policy
    stripped = TensorDictSequential(*[m for m in policy.module])
    assert torch.equal(stripped(batch.clone())["action_chunk"], plain)
    assert torch.equal(policy(batch.clone())["action_chunk"], plain)


def test_task_prompts_load_grows_to_the_stored_tasks():
    prompts = TaskSpecificPrompts(num_prompts=5, width=32)
    for _ in range(3):
        prompts.add_task()
    assert [p.shape for p in prompts.task_parameters(0)] == [(5, 32)]
    again = TaskSpecificPrompts(num_prompts=5, width=32)
    again.load_state_dict(prompts.state_dict())
    assert len(again.table) == 3 and torch.equal(again.task_parameters(2)[0], prompts.task_parameters(2)[0])


def test_projection_kinds_and_fusion_broadcast():
    p_hat = torch.randn(2, 5, 8)
    assert torch.allclose(PromptProjection("avg", 5, 8)(p_hat), p_hat.mean(1))
    assert PromptProjection("linear", 5, 8)(p_hat).shape == (2, 8)
    assert PromptProjection("mlp", 5, 8)(p_hat).shape == (2, 8)
    assert sum(p.numel() for p in PromptProjection("avg", 5, 8).parameters()) == 0
    with pytest.raises(ValueError, match="one of"):
        PromptProjection("max", 5, 8)
    fusion = PromptFusion(8, 5, "avg")
    td = TensorDict({"features": {"x": torch.zeros(2, 3, 8), "prompts": p_hat}}, [2])
    x_out = fusion(td)["features", "x"]
    assert torch.allclose(x_out, p_hat.mean(1, keepdim=True).expand(2, 3, 8))


@pytest.mark.parametrize("suite_file", ["envs/mini.yaml", "envs/fsail15.yaml"])
def test_lookup_finds_the_task_of_held_out_paraphrases(encoder, suite_file):
    suite = load_suite(suite_file)
    lookup = InstructionTaskLookup(suite.instructions, encoder)
    for slot, task in enumerate(suite.tasks):
        lookup.register(slot, [task.instruction_id])  # only the training instruction
    assert lookup.lookup([t.instruction_id for t in suite.tasks]) == list(range(len(suite.tasks)))
    paraphrases = [(slot, p) for slot, t in enumerate(suite.tasks) for p in t.paraphrase_ids]
    found = lookup.lookup([p for _, p in paraphrases])
    hits = sum(f == slot for (slot, _), f in zip(paraphrases, found))
    # measured: 11/15 (mini) and 32/45 (fsail15); chance is 1/5 and 1/15 (tools/bench_lookup.py)
    assert hits / len(paraphrases) >= 0.65, f"{hits}/{len(paraphrases)} paraphrases found their task"


def test_the_margin_rule_reports_an_instruction_between_two_tasks(encoder):
    instructions = ["push the cube to the goal region", "pull the cube back to the goal region",
                    "move the cube to the goal region"]
    lookup = InstructionTaskLookup(instructions, encoder, margin=0.05)
    lookup.register(0, [0])
    lookup.register(1, [1])
    picked, gap, ambiguous = lookup.resolve(torch.tensor([0, 1, 2]))
    assert picked[:2].tolist() == [0, 1] and not ambiguous[:2].any()  # its own words: clear
    assert ambiguous[2] and gap[2] < 0.05  # equally far from both
    off = InstructionTaskLookup(instructions, encoder)
    off.register(0, [0])
    off.register(1, [1])
    assert not off.resolve(torch.tensor(2))[2]  # the rule off


def _scene_lookup(suite, cache, encoder):
    """The lookup TSP builds: every suite wording, the layout and the scene keys of each task's
    real demos."""
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.store import load_demos
    from topic_rl.modules.tsp import observation_signature

    lookup = InstructionTaskLookup(suite.instructions, encoder)
    for slot, task in enumerate(suite.tasks):
        demos = load_demos(demo_entry(task, cache))
        lookup.register(slot, [task.instruction_id, *task.paraphrase_ids], observation_signature(demos["observation"]))
        lookup.register_scene(slot, demos["observation"], demos["episode"])
    return lookup


def test_lookup_tells_tasks_of_one_layout_apart_by_their_scenes(tiny_suite, demo_cache, encoder):
    """PushCube and PullCube have the same state entries, and wordings such as "move the cube
    onto the target" fit both: their demos' goals lie on opposite sides of the cube."""
    from topic_rl.envs import make_env

    lookup = _scene_lookup(tiny_suite, demo_cache, encoder)
    state = lookup.state_dict()
    again = InstructionTaskLookup(tiny_suite.instructions, encoder)
    again.load_state_dict(state)  # the scene keys travel with the strategy's checkpoint
    neutral = tiny_suite.instructions.index("move the block to the goal")  # PushCube's, but fits both
    for slot, task in enumerate(tiny_suite.tasks[:2]):
        env = make_env(task, tiny_suite)
        try:
            starts = [env.reset(TensorDict({"episode_seed": torch.tensor(s)}, []))["observation"].clone()
                      for s in task.eval_seeds]
        finally:
            env.close()
        for obs in starts:
            for lk in (lookup, again):
                assert lk.lookup([neutral], None) == [0]  # the words alone: PushCube's paraphrase
                assert int(lk.resolve(torch.tensor(neutral), observation=obs)[0]) == slot, task.name
                td = TensorDict({"instruction": torch.tensor(task.instruction_id), "observation": obs}, [])
                assert int(lk(td)["task_index"]) == slot


@pytest.mark.slow
def test_every_fsail15_task_is_found_from_wordings_it_never_registered(encoder, tmp_path):
    """tools/bench_lookup.py's test: each task's held-out eval_paraphrases, from a real reset of
    its env; PushCube and PullCube (one layout) also get scene keys from 5 fresh demos each."""
    from dataclasses import replace

    from topic_rl.data.generate import demo_entry, generate_suite
    from topic_rl.data.store import load_demos
    from topic_rl.envs import make_env
    from topic_rl.modules.tsp import observation_signature

    suite = load_suite("envs/fsail15.yaml")
    pair = {n: replace(suite.task(n), num_demos=5, demo_seed_budget=20) for n in ("PushCube", "PullCube")}
    generate_suite(replace(suite, tasks=tuple(pair.values())), tmp_path, workers=2)
    lookup = InstructionTaskLookup(suite.instructions, encoder)
    starts = {}
    for slot, task in enumerate(suite.tasks):
        env = make_env(task, suite)
        try:
            starts[task.name] = [env.reset(TensorDict({"episode_seed": torch.tensor(s)}, []))["observation"].clone()
                                 for s in list(task.eval_seeds)[:4]]
        finally:
            env.close()
        lookup.register(slot, [task.instruction_id, *task.paraphrase_ids], observation_signature(starts[task.name][0]))
        if task.name in pair:
            demos = load_demos(demo_entry(pair[task.name], tmp_path))
            lookup.register_scene(slot, demos["observation"], demos["episode"])
    for slot, task in enumerate(suite.tasks):
        for pid, obs in zip(task.eval_paraphrase_ids, starts[task.name]):
            assert int(lookup.resolve(torch.tensor(pid), observation=obs)[0]) == slot, (task.name, suite.instructions[pid])
