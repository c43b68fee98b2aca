import json

import pytest
import torch
from tensordict import TensorDict

from topic_rl.continual import make_strategy
from topic_rl.continual.trainer import BCConfig
from topic_rl.data.buffers import ActionTargets
from topic_rl.fsail.evaluator import EvalConfig, Evaluator
from topic_rl.fsail.runner import RunCheckpointError, run_fsail
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _run(method, suite, cache, encoder, out, base_dir=None, stop_after=None, shot_seed_episodes=0,
         action="dense", base_threads=None, keypose_options=None, **options):
    torch.manual_seed(0)
    horizon = 4 if action == "dense" else 1
    # key poses as the recipes run them: the scene seen from the gripper, chosen templates
    keypose = {} if action == "dense" else dict(positions="tcp", **(keypose_options or {}))
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=horizon, width=32, depth=1,
                         action=action, **keypose)
    strategy = make_strategy(method, policy, encoder, base=BCConfig(steps=40, batch_size=32, progress=False),
                             session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False),
                             **options)
    stream = FSAILStream(suite, shots=1, seed=0, horizon=ActionTargets(action, horizon),
                         memory_per_task=strategy.memory_per_task, access=strategy.access, root=cache)
    evaluator = Evaluator(suite, EvalConfig(episodes=1, repeats=1, num_workers=1, progress=False,
                                            action=action, steps_per_chunk=None if action == "dense" else 1))
    return run_fsail(strategy, stream, evaluator, out_dir=out, base_dir=base_dir, stop_after=stop_after,
                     run_info={"method": method}, shot_seed_episodes=shot_seed_episodes,
                     base_threads=base_threads)


def test_resume_after_kill_between_sessions_gives_identical_matrix(tiny_suite, demo_cache, encoder, tmp_path):
    full = _run("finetune", tiny_suite, demo_cache, encoder, tmp_path / "full")
    assert full["complete"] and len(full["acc_matrix"]) == 2
    assert full["shot_seed_success"] is None  # the diagnostic is off by default
    assert full["acc_matrix"][0][2] is None  # PickCube unseen after session 0
    assert all(v is not None for v in full["acc_matrix"][1])

    part = _run("finetune", tiny_suite, demo_cache, encoder, tmp_path / "killed", stop_after=0)
    assert not part["complete"] and len(part["acc_matrix"]) == 1
    resumed = _run("finetune", tiny_suite, demo_cache, encoder, tmp_path / "killed")
    assert resumed["acc_per_repeat"] == full["acc_per_repeat"]
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)["strategy"]["policy"]
    b = torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=False)["strategy"]["policy"]
    # the same weights, bit for bit, not just the same successes
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))

    with pytest.raises(RunCheckpointError, match="another run configuration"):
        _run("replay", tiny_suite, demo_cache, encoder, tmp_path / "full")

    # a damaged checkpoint (e.g. truncated by a full disk) is named, not read, and kept
    bad = tmp_path / "bad" / "checkpoint.pt"
    bad.parent.mkdir()
    bad.write_bytes((tmp_path / "full" / "checkpoint.pt").read_bytes()[:1000])
    with pytest.raises(RunCheckpointError, match=r"checkpoint.pt: unreadable run checkpoint .*delete it"):
        _run("finetune", tiny_suite, demo_cache, encoder, bad.parent)
    assert bad.stat().st_size == 1000


@pytest.mark.slow  # a full run (20 s): -m slow, for the default suite's time
def test_base_threads_apply_while_the_base_session_trains_and_are_restored(tiny_suite, demo_cache, encoder,
                                                                         tmp_path, monkeypatch):
    import os

    from topic_rl.continual.base import Strategy
    from topic_rl.fsail.runner import torch_threads

    seen, fit = [], Strategy.fit

    def recording_fit(self, session, *args, **kwargs):
        seen.append((session.index, torch.get_num_threads()))
        return fit(self, session, *args, **kwargs)

    monkeypatch.setattr(Strategy, "fit", recording_fit)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _run("finetune", tiny_suite, demo_cache, encoder, tmp_path / "run", base_threads=0)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert seen == [(0, len(os.sched_getaffinity(0))), (1, 1)]
    with torch_threads(None):  # None leaves them as they are
        assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="base_threads must be >= 0"):
        run_fsail(None, None, None, out_dir=tmp_path / "bad", base_threads=-1)


@pytest.mark.slow  # a key-pose run (about 20 s)
def test_toward_frames_in_the_sessions_only_are_off_while_the_base_seeds_and_trains(tiny_suite, demo_cache,
                                                                                  encoder, tmp_path, monkeypatch):
    from topic_rl.continual.base import Strategy
    from topic_rl.modules.keypose_head import KeyPoseHead

    seen, begin = [], Strategy.begin_session

    def recording_begin(self, session):  # where the session seeds its templates
        head = next(m for m in self.policy.modules() if isinstance(m, KeyPoseHead))
        seen.append((session.index, head.toward_frames))
        return begin(self, session)

    monkeypatch.setattr(Strategy, "begin_session", recording_begin)
    _run("finetune", tiny_suite, demo_cache, encoder, tmp_path / "run", action="keypose",
         keypose_options={"keypose_toward_frames": "sessions"})
    assert seen == [(0, False), (1, True)]


@pytest.mark.slow
def test_replay_resumes_after_a_kill_past_the_first_incremental_session(tiny_suite_path, demo_cache, encoder, tmp_path):
    from topic_rl.data.generate import demo_key
    from topic_rl.envs import load_suite

    # the tiny suite with PullCube made a session of its own: three sessions, the same demos
    path = tmp_path / "three.yaml"
    text = tiny_suite_path.read_text()
    path.write_text(text.replace("PullCube-v1\n    split: base", "PullCube-v1\n    split: incremental"))
    suite, tiny = load_suite(path), load_suite(tiny_suite_path)
    assert [t.name for t in suite.incremental_tasks] == ["PullCube", "PickCube"]
    assert all(demo_key(t) == demo_key(tiny.task(t.name)) for t in suite.tasks)

    full = _run("replay", suite, demo_cache, encoder, tmp_path / "full")
    _run("replay", suite, demo_cache, encoder, tmp_path / "killed", stop_after=1)
    # the checkpoint of session 1 holds session 0's memory; session 2 adds PullCube's share
    resumed = _run("replay", suite, demo_cache, encoder, tmp_path / "killed")
    assert resumed["complete"] and resumed["acc_per_repeat"] == full["acc_per_repeat"]
    assert resumed["replay_memory"]["episodes"] == {"PushCube": 2, "PullCube": 1}
    a, b = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=False)["strategy"]["policy"]
            for d in ("full", "killed"))
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))

    ckpt = tmp_path / "killed" / "checkpoint.pt"  # a memory that no longer matches is refused
    state = torch.load(ckpt, weights_only=False)
    state["completed"] = 1
    state["stream"]["memory"]["kept"]["PushCube"]["episodes"] = [99]
    torch.save(state, ckpt)
    with pytest.raises(RunCheckpointError, match="replay memory rebuilt on resume differs"):
        _run("replay", suite, demo_cache, encoder, tmp_path / "killed")


# tsp's code path is topic's less the merge, replay and joint are data-side (their sources are
# tested in tests/continual): they run with -m slow, to keep the default suite's time
@pytest.mark.parametrize("method", ["ewc", "sprompts", "topic",
                                    *(pytest.param(m, marks=pytest.mark.slow) for m in ("replay", "tsp", "joint"))])
def test_every_method_runs_and_shares_the_base_session(method, tiny_suite, demo_cache, encoder, tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "shared_base"
    out = tmp_path_factory.mktemp(method)
    stored = (base / "policy.pt").read_bytes() if (base / "policy.pt").is_file() else None
    result = _run(method, tiny_suite, demo_cache, encoder, out, base_dir=base)
    assert (base / "policy.pt").is_file() and (base / "eval.json").is_file()
    saved = json.loads((out / "results.json").read_text())
    # the first method to run trains the base; every later one loads it and leaves it as it was
    assert ("shared_base" in saved["wall_times"][0]) == (stored is not None)
    if stored is not None:
        assert (base / "policy.pt").read_bytes() == stored
    assert saved["method"] == method and saved["complete"] and saved["tasks"] == ["PushCube", "PullCube", "PickCube"]
    assert saved["reference"] == (method == "joint")
    assert set(saved["metrics"]) >= {"average_acc", "per_session_acc", "forgetting", "bwt", "fwt"}
    assert saved["versions"]["torchrl"] and saved["wall_times"][0]["session"] == 0
    if method == "replay":
        assert saved["replay_memory"] == {"per_task": 2, "episodes": {"PushCube": 2, "PullCube": 2}}
    assert result["acc_matrix"] == saved["acc_matrix"]
    if method in ("tsp", "topic"):  # they find each episode's task themselves: every pick is logged
        assert saved["lookup_accuracy"] == 1.0
        assert saved["lookup_per_session"] == {"0": {"PushCube": 1.0, "PullCube": 1.0},
                                               "1": {"PushCube": 1.0, "PullCube": 1.0, "PickCube": 1.0}}
        seed, instruction, picked, ambiguous = saved["lookup"]["1"]["PickCube"]["episodes"][0]
        assert (seed, picked, ambiguous) == (1000000, "PickCube", False)
        assert instruction == tiny_suite.task("PickCube").instruction_id
    else:
        assert saved["lookup_accuracy"] is None


@pytest.mark.slow  # a diagnostic tool's path (30 s), not the benchmark's
def test_shot_seed_diagnostic_rolls_out_each_new_task_from_its_own_shots(tiny_suite, demo_cache, encoder, tmp_path):
    part = _run("finetune", tiny_suite, demo_cache, encoder, tmp_path, stop_after=0, shot_seed_episodes=1)
    assert part["shot_seed_success"] is None  # none after the base session
    result = _run("finetune", tiny_suite, demo_cache, encoder, tmp_path, shot_seed_episodes=1)
    rates = result["shot_seed_success"]
    assert list(rates) == ["1"] and list(rates["1"]) == ["PickCube"] and rates["1"]["PickCube"] in (0.0, 1.0)
    assert json.loads((tmp_path / "results.json").read_text())["shot_seed_success"] == rates
    # resuming a finished run keeps it
    assert _run("finetune", tiny_suite, demo_cache, encoder, tmp_path, shot_seed_episodes=1)["shot_seed_success"] == rates


def test_stage_two_is_the_same_whether_the_shared_base_was_trained_or_loaded(tiny_suite, demo_cache, encoder,
                                                                             tmp_path):
    # the first run trains the shared base (drawing many batches), the second loads it
    base = tmp_path / "base"
    for name in ("trained", "loaded"):
        _run("topic", tiny_suite, demo_cache, encoder, tmp_path / name, base_dir=base, stop_after=0,
             stage2_steps=10)
    states = [torch.load(tmp_path / n / "checkpoint.pt", weights_only=False)["strategy"] for n in ("trained", "loaded")]
    stored = torch.load(base / "policy.pt", weights_only=False)
    assert "prompts" not in stored  # the shared plain base: the policy's weights only
    pa, pb = (s["prompts"] for s in states)
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    a, b = (s["graph"] for s in states)
    assert a["names"] == b["names"] == ["PushCube", "PullCube"]
    for wa, wb in zip(a["weights"], b["weights"]):
        wa, wb = TensorDict(wa, []), TensorDict(wb, [])
        assert all(torch.equal(wa[k], wb[k]) for k in wa.keys(True, True))
    assert all(torch.equal(x, y) for x, y in zip(a["descriptors"], b["descriptors"]))


def test_checkpoints_and_the_base_evaluation_match_by_suite_content_not_path(tiny_suite_path, tmp_path):
    # a clone elsewhere (or a moved checkout) must resume its runs and reuse the shared evaluation
    from topic_rl.envs import load_suite
    from topic_rl.fsail.runner import _eval_fingerprint, fingerprints_match

    copy = tmp_path / "elsewhere" / tiny_suite_path.name
    copy.parent.mkdir()
    copy.write_text(tiny_suite_path.read_text())
    here, there = (Evaluator(load_suite(p), EvalConfig(episodes=1)) for p in (tiny_suite_path, copy))
    assert _eval_fingerprint(here) == _eval_fingerprint(there)
    changed = tmp_path / "changed" / tiny_suite_path.name
    changed.parent.mkdir()
    changed.write_text(tiny_suite_path.read_text() + "\n# edited\n")
    edited = _eval_fingerprint(Evaluator(load_suite(changed), EvalConfig(episodes=1)))
    assert not fingerprints_match(edited, _eval_fingerprint(here), tiny_suite_path)
    # fingerprints written before this (the suite's path, no hash) still match by file name
    current = {"run": {"method": "finetune"}, **_eval_fingerprint(here)}
    legacy = {**{k: v for k, v in current.items() if k != "suite_sha256"}, "suite": str(copy)}
    assert fingerprints_match(legacy, current, tiny_suite_path)
    assert not fingerprints_match({**legacy, "run": {"method": "replay"}}, current, tiny_suite_path)
    assert not fingerprints_match({**legacy, "suite": str(copy.with_name("other.yaml"))}, current, tiny_suite_path)


# each method's own state round trip is in tests/continual/test_lora.py and test_packnet.py;
# their run-level resume (three FSAIL runs each, about 2 min) runs with -m slow
@pytest.mark.parametrize("method, options", [pytest.param("lora", {"rank": 4}, marks=pytest.mark.slow),
                                             pytest.param("packnet", {"retrain_steps": 5}, marks=pytest.mark.slow)])
def test_adapter_methods_resume_after_kill_between_sessions_with_identical_matrix(method, options, tiny_suite,
                                                                                  demo_cache, encoder, tmp_path):
    full = _run(method, tiny_suite, demo_cache, encoder, tmp_path / "full", action="keypose", **options)
    assert full["complete"] and all(v is not None for v in full["acc_matrix"][1])
    part = _run(method, tiny_suite, demo_cache, encoder, tmp_path / "killed", action="keypose", stop_after=0,
                **options)
    assert not part["complete"]
    resumed = _run(method, tiny_suite, demo_cache, encoder, tmp_path / "killed", action="keypose", **options)
    assert resumed["acc_per_repeat"] == full["acc_per_repeat"]
    a, b = (torch.load(tmp_path / run / "checkpoint.pt", weights_only=False)["strategy"] for run in ("full", "killed"))
    assert a["slots"] == b["slots"] == {"PushCube": 0, "PullCube": 1, "PickCube": 2}
    assert all(torch.equal(a["policy"][k], b["policy"][k]) for k in a["policy"]
               if isinstance(a["policy"][k], torch.Tensor))  # bit for bit
    if method == "lora":  # every task's folded weights
        for wa, wb in zip(a["task_weights"], b["task_weights"], strict=True):
            wa, wb = TensorDict(wa, []).flatten_keys("."), TensorDict(wb, []).flatten_keys(".")
            assert all(torch.equal(wa[k], wb[k]) for k in wa.keys())
    else:  # every element's owner
        assert all(torch.equal(a["owner"][k], b["owner"][k]) for k in a["owner"])
    saved = json.loads((tmp_path / "full" / "results.json").read_text())
    assert saved["lookup_accuracy"] == 1.0 and saved["method"] == method
    assert ("adapter_params" if method == "lora" else "packnet_elements") in saved["extras"]


# TOPIC covers the most of the key-pose code paths (prompts, per-task weights, the merge);
# the other six run with -m slow, to keep the default suite's time
@pytest.mark.parametrize("method", ["topic", *(pytest.param(m, marks=pytest.mark.slow) for m in
                                               ("finetune", "sprompts", "replay", "ewc", "tsp", "lora", "packnet", "joint"))])
def test_every_method_runs_on_key_pose_actions(method, tiny_suite, demo_cache, encoder, tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "shared_keypose_base"
    out = tmp_path_factory.mktemp(f"keypose-{method}")
    result = _run(method, tiny_suite, demo_cache, encoder, out, base_dir=base, action="keypose")
    saved = json.loads((out / "results.json").read_text())
    assert saved["complete"] and saved["method"] == method
    assert saved["config"] is None and result["acc_matrix"] == saved["acc_matrix"]
    # the key-pose evaluation is not the dense one's: a checkpoint of one is not resumed as the other
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["fingerprint"]["eval"]["action"] == "keypose"
    state = ckpt["strategy"]
    policy = state["policy"]
    used = next(v for k, v in policy.items() if k.endswith("template_used"))
    assert 0 < int(used.sum()) < len(used)  # the base's templates, then the new task's, some free
    if method in ("topic", "tsp"):
        # templates seeded for the new task reach the stored W_base every head is merged with
        # (+-2 at seeding; a free slot's gripper logit stays near 0)
        w_base = TensorDict(state["w_base"], []).flatten_keys(".")
        grip = next(v for k, v in w_base.items() if k.endswith("proto_gripper"))
        assert (grip[used].abs() > 1).all() and (grip[~used].abs() < 1).all()


JOB = """
import hashlib, json, sys
import torch
import topic_rl
from topic_rl.continual import make_strategy
from topic_rl.continual.trainer import BCConfig
from topic_rl.envs import load_suite
from topic_rl.fsail.evaluator import EvalConfig, Evaluator
from topic_rl.fsail.runner import run_fsail
from topic_rl.fsail.stream import FSAILStream
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder

from pathlib import Path

suite_path, cache, base, out = map(Path, sys.argv[1:])
torch.set_num_threads(1)
torch.manual_seed(0)
suite, encoder = load_suite(suite_path), FrozenTextEncoder()
policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=4, width=32, depth=1)
strategy = make_strategy("finetune", policy, encoder, base=BCConfig(steps=40, batch_size=32, progress=False),
                         session=BCConfig(steps=20, batch_size=16, warmup_steps=5, progress=False))
stream = FSAILStream(suite, shots=1, seed=0, horizon=4, root=cache)
evaluator = Evaluator(suite, EvalConfig(episodes=1, repeats=1, num_workers=1, progress=False))
result = run_fsail(strategy, stream, evaluator, out_dir=out, base_dir=base, stop_after=0, run_info={"method": "finetune"})
digest = hashlib.sha256(b"".join(v.numpy().tobytes() for v in policy.state_dict().values()
                                 if isinstance(v, torch.Tensor))).hexdigest()
print(json.dumps({"trained": "shared_base" not in result["wall_times"][0], "weights": digest,
                  "acc": result["acc_matrix"]}))
"""


@pytest.mark.slow  # 30-60 s: three processes on two cores
def test_jobs_started_together_train_the_shared_base_once(tiny_suite_path, demo_cache, tmp_path):
    """Three grid jobs (processes) start at once on one base folder: one trains and evaluates
    the base session, the others wait and load it, bit for bit."""
    import subprocess
    import sys

    base = tmp_path / "base"
    procs = [subprocess.Popen([sys.executable, "-c", JOB, str(tiny_suite_path), str(demo_cache), str(base),
                               str(tmp_path / f"job{i}")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(3)]
    outs = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-3000:]
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    assert sum(o["trained"] for o in outs) == 1
    assert len({o["weights"] for o in outs}) == 1 and len({json.dumps(o["acc"]) for o in outs}) == 1
    assert sorted(p.name for p in base.iterdir()) == ["base.lock", "eval.json", "eval.lock", "policy.pt"]
