import pytest
import torch

from topic_rl.data.generate import demo_entry
from topic_rl.data.store import load_demos
from topic_rl.fsail.evaluator import ChunkExecutor, EvalConfig, Evaluator


class ScriptedReplay:
    """Plays stored demos open loop: one query per episode returns the whole demo."""

    def __init__(self, demos, horizon, action_dim):
        self.chunks = []
        for ep in range(int(demos["episode"].max()) + 1):
            actions = demos["action"][demos["episode"] == ep]
            chunk = torch.zeros(horizon, action_dim)
            chunk[: len(actions)] = actions
            self.chunks.append(chunk)
        self.calls = 0

    def __call__(self, td):
        chunk = self.chunks[self.calls % len(self.chunks)]
        self.calls += 1
        return td.set("action_chunk", chunk.expand(td.shape[0], *chunk.shape).clone())


def test_scripted_replay_succeeds_and_idle_fails(demo_cache, tiny_suite):
    task = tiny_suite.task("PickCube")
    demos = load_demos(demo_entry(task, demo_cache))
    seeds = sorted(set(demos["seed"].tolist()))
    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=1, progress=False))
    replay = ScriptedReplay(demos, task.max_episode_steps, 7)
    assert evaluator.run_episodes(replay, task, seeds).tolist() == [True, True]
    assert replay.calls == 2  # one query per episode: the chunk covers the whole episode

    def idle(td):
        return td.set("action_chunk", torch.zeros(td.shape[0], 4, 7))

    # two workers, three episodes: the arm holds still and never succeeds
    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=2, progress=False))
    short = tiny_suite.task("PushCube")
    from dataclasses import replace
    short = replace(short, max_episode_steps=8)
    assert evaluator.run_episodes(idle, short, [10, 11, 12]).tolist() == [False, False, False]


def test_evaluation_leaves_this_process_thread_count_alone(tiny_suite):
    # torchrl's batched envs reset it on close; later training must run with the threads it was given
    from dataclasses import replace

    short = replace(tiny_suite.task("PushCube"), max_episode_steps=4)
    idle = lambda td: td.set("action_chunk", torch.zeros(td.shape[0], 4, 7))  # noqa: E731
    torch.set_num_threads(1)
    for backend in ("serial", "parallel"):
        evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=2, progress=False, backend=backend))
        evaluator.run_episodes(idle, short, [10, 11])
        assert torch.get_num_threads() == 1, backend


def test_evaluate_uses_disjoint_eval_seeds(tiny_suite):
    evaluator = Evaluator(tiny_suite, EvalConfig(episodes=1, repeats=2))
    task = tiny_suite.task("PushCube")
    assert evaluator.seeds(task, 0) == [task.eval_seed]
    assert evaluator.seeds(task, 1) == [task.eval_seed + 1]
    assert not set(evaluator.seeds(task, 1)) & set(task.demo_seeds)
    with pytest.raises(ValueError, match="run past its 2 evaluation seeds"):
        evaluator.seeds(task, 2)


def test_receding_horizon_and_ensembling():
    from tensordict import TensorDict

    calls = []

    def policy(td):
        calls.append(1)
        k = float(len(calls))
        return td.set("action_chunk", torch.arange(3.0).view(1, 3, 1).expand(2, 3, 1) + 10 * k)

    td = TensorDict({}, batch_size=[2])
    ex = ChunkExecutor(2, EvalConfig(steps_per_chunk=2))
    acts = [ex.act(policy, td)[0, 0].item() for _ in range(3)]
    assert acts == [10.0, 11.0, 20.0] and len(calls) == 2  # 2 actions per query
    ex.reset(torch.tensor([True, False]))  # worker 0's episode ended
    assert ex.act(policy, td)[:, 0].tolist() == [30.0, 21.0]  # only worker 0 takes the new chunk

    calls.clear()
    ens = ChunkExecutor(2, EvalConfig(temporal_ensemble=True, ensemble_decay=0.0))
    first = ens.act(policy, td)[0, 0].item()  # only the newest prediction: 10
    second = ens.act(policy, td)[0, 0].item()  # mean of 11 (made at t0) and 20 (at t1)
    assert first == 10.0 and second == pytest.approx(15.5)


def test_record_video_of_a_scripted_replay(demo_cache, tiny_suite, tmp_path):
    import imageio.v2 as imageio

    task = tiny_suite.task("PickCube")
    demos = load_demos(demo_entry(task, demo_cache))
    seed = int(demos["seed"][0])
    replay = ScriptedReplay(demos, task.max_episode_steps, 7)
    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=1, progress=False))
    path = tmp_path / "videos" / "pick.mp4"
    assert evaluator.record_video(replay, task, seed, path)  # the demo succeeds on camera too
    frames = imageio.mimread(path)
    assert len(frames) > 5 and frames[0].ndim == 3 and frames[0].std() > 1


def test_play_episode_shows_every_state_of_the_episode(demo_cache, tiny_suite):
    task = tiny_suite.task("PickCube")
    demos = load_demos(demo_entry(task, demo_cache))
    seed = int(demos["seed"][0])
    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=1, progress=False))
    seen = []
    success = evaluator.play_episode(ScriptedReplay(demos, task.max_episode_steps, 7), task, seed,
                                     lambda td, env: seen.append(td.clone()))
    assert success and bool(seen[-1]["done"]) and not any(bool(td.get("done", False)) for td in seen[:-1])
    assert len(seen) >= 2 and "observation" in seen[0].keys()
    assert any(bool(td["success"]) for td in seen[1:])


def test_a_policy_in_training_mode_acts_in_eval_mode_and_gets_its_modes_back(tiny_suite):
    # a policy loaded from a checkpoint is in training mode (torch's default): its rollouts must
    # not carry training-time observation noise
    from dataclasses import replace

    class ModeRecorder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = torch.nn.Linear(1, 1)
            self.modes = []

        def forward(self, td):
            self.modes.append((self.training, self.inner.training))
            return td.set("action_chunk", torch.zeros(td.shape[0], 4, 7))

    policy = ModeRecorder()
    policy.inner.eval()  # a mixed state is restored as it was
    short = replace(tiny_suite.task("PushCube"), max_episode_steps=4)
    Evaluator(tiny_suite, EvalConfig(num_workers=1, progress=False)).run_episodes(policy, short, [10])
    assert policy.modes and set(policy.modes) == {(False, False)}
    assert policy.training and not policy.inner.training


def test_eval_config_refuses_bad_values_before_anything_runs():
    with pytest.raises(ValueError, match="eval.backend must be 'parallel' or 'serial', got 'threads'"):
        EvalConfig(backend="threads")
    with pytest.raises(ValueError, match="eval.episodes must be at least 1"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="eval.steps_per_chunk must be at least 1"):
        EvalConfig(steps_per_chunk=0)


def test_a_stochastic_policy_draws_the_same_actions_each_call_and_leaves_the_callers_rng(tiny_suite):
    from dataclasses import replace

    short = replace(tiny_suite.task("PushCube"), max_episode_steps=4)
    drawn: list[torch.Tensor] = []

    def noisy(td):  # a sampling head, as the diffusion head is
        chunk = 0.1 * torch.randn(td.shape[0], 4, 7)
        drawn.append(chunk)
        return td.set("action_chunk", chunk)

    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=2, backend="serial", temporal_ensemble=True,
                                                 progress=False))  # a query every step
    torch.manual_seed(123)
    before = torch.get_rng_state()
    evaluator.run_episodes(noisy, short, [10, 11])
    first, drawn[:] = list(drawn), []
    assert torch.equal(torch.get_rng_state(), before)
    evaluator.run_episodes(noisy, short, [10, 11])
    assert len(first) == len(drawn) > 1 and all(torch.equal(a, b) for a, b in zip(first, drawn))
    drawn.clear()
    evaluator.run_episodes(noisy, short, [12, 13])  # other seeds: other draws
    assert not torch.equal(first[0], drawn[0])


def test_paraphrase_evaluation_words_each_episode_and_logs_what_it_was_taken_for(tiny_suite):
    from dataclasses import replace

    push = tiny_suite.task("PushCube")
    with pytest.raises(ValueError, match=r"tiny.yaml: task PushCube has no eval_paraphrases"):
        Evaluator(tiny_suite, EvalConfig(instructions="paraphrase", progress=False)).instruction_of(push, 1000000)
    # the suite's own paraphrases stand in for held-out wordings here
    task = replace(push, eval_paraphrase_ids=push.paraphrase_ids[:2])
    suite = replace(tiny_suite, tasks=(task,))
    given, asked = [], []

    def idle(td):
        given.append(td["instruction"].reshape(-1).tolist())
        return td.set("action_chunk", torch.zeros(td.shape[0], 4, 7))

    def identify(td):
        asked.append(td["instruction"].reshape(-1).tolist())
        return [("PullCube", True)] * td["instruction"].numel()

    evaluator = Evaluator(suite, EvalConfig(instructions="paraphrase", num_workers=2, backend="serial",
                                            episodes=2, repeats=1, progress=False))
    result = evaluator.evaluate(idle, [task], identify=identify)
    assert result["PushCube"].tolist() == [0.0]
    words = list(push.paraphrase_ids[:2])  # seed 1000000 the first wording, 1000001 the second
    assert asked == [words] and all(g == words for g in given)
    assert evaluator.lookup["PushCube"] == {
        "accuracy": 0.0, "picked": {"PullCube": 2}, "ambiguous": 2,
        "episodes": [[1000000, words[0], "PullCube", True], [1000001, words[1], "PullCube", True]]}
