import pytest
import torch

from topic_rl.continual.base import MixedSource
from topic_rl.continual.trainer import (
    BCConfig,
    BCTrainer,
    CheckpointError,
    NormalizedActionLoss,
    fit_normalization,
)
from topic_rl.data.buffers import build_session_buffers
from topic_rl.modules.policy import action_head, make_policy, state_tokenizer
from topic_rl.modules.text import FrozenTextEncoder


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _policy(encoder, suite, entries, width=32):
    torch.manual_seed(0)
    return make_policy(suite.instructions, encoder, entries, action_dim=7, horizon=4, width=width, depth=1)


def test_bc_reduces_loss_and_checkpoint_reloads(encoder, demo_cache, tiny_suite, tmp_path):
    buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=0, root=demo_cache)
    part = buffers.partition(0)
    sample = part.sample(8)
    entries = {k for td in sample.tensordicts for k in td["observation"].keys(True, True)}
    policy = _policy(encoder, tiny_suite, entries)
    state_tokenizer(policy).fit_normalization(
        [part.task_buffer(t)[:]["observation"] for t in part.task_names])
    ckpt = tmp_path / "bc.pt"
    trainer = BCTrainer(policy, BCConfig(steps=150, batch_size=32, lr=1e-3, warmup_steps=10,
                                         checkpoint_every=50, progress=False), checkpoint=ckpt)
    probe = part.sample(32)
    before = trainer.batch_loss(probe).item()
    out = trainer.fit(part)
    after = trainer.batch_loss(probe).item()
    assert after < 0.6 * before, (before, after)
    assert out["samples_per_s"] > 0 and ckpt.is_file()

    reloaded = _policy(encoder, tiny_suite, entries)
    again = BCTrainer(reloaded, BCConfig(steps=150, batch_size=32, lr=1e-3, warmup_steps=10,
                                         progress=False), checkpoint=ckpt)
    assert again.step == 150
    td = probe.tensordicts[0].clone()
    assert torch.equal(policy(td.clone())["action_chunk"], reloaded(td.clone())["action_chunk"])
    assert again.fit(part) == out  # finished: the stored figures, no step retrained

    # other BC settings (a longer schedule, another lr) or another fingerprint: refused, kept
    for cfg, fp in [(BCConfig(steps=300, batch_size=32, lr=1e-3, warmup_steps=10), None),
                    (BCConfig(steps=150, batch_size=32, lr=3e-4, warmup_steps=10), None),
                    (BCConfig(steps=150, batch_size=32, lr=1e-3, warmup_steps=10), {"width": 64})]:
        with pytest.raises(CheckpointError, match="written under other settings"):
            BCTrainer(_policy(encoder, tiny_suite, entries), cfg, checkpoint=ckpt, fingerprint=fp)
    assert ckpt.is_file()

    same = BCConfig(steps=150, batch_size=32, lr=1e-3, warmup_steps=10, progress=False)
    # drawn from two generators, written with one: refused when training would start
    other = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=1, root=demo_cache).partition(0)
    mixed = MixedSource([part, other], [1, 1])
    with pytest.raises(CheckpointError, match="1 sampler generator states, this run draws from 2"):
        BCTrainer(_policy(encoder, tiny_suite, entries), same, checkpoint=ckpt).fit(mixed)
    # a checkpoint from before fingerprints were kept: resumed, with a warning naming it
    state = torch.load(ckpt, weights_only=False)
    del state["fingerprint"]
    old = tmp_path / "old.pt"
    torch.save(state, old)
    with pytest.warns(UserWarning, match="old.pt: written before checkpoints kept a fingerprint"):
        assert BCTrainer(_policy(encoder, tiny_suite, entries), same, checkpoint=old,
                         fingerprint={"width": 32}).step == 150
    torch.save(policy.state_dict(), old)  # a policy's state dict is not a trainer checkpoint
    with pytest.raises(CheckpointError, match="not a BC trainer checkpoint"):
        BCTrainer(_policy(encoder, tiny_suite, entries), same, checkpoint=old)

    wider = _policy(encoder, tiny_suite, entries, width=48)
    with pytest.raises(CheckpointError, match="does not fit this policy"):
        BCTrainer(wider, BCConfig(steps=150, batch_size=32, lr=1e-3, warmup_steps=10),
                  checkpoint=ckpt)


@pytest.mark.parametrize("head", ["mlp", "diffusion"])  # diffusion: its noise draws resume too
def test_resumed_training_equals_an_uninterrupted_run(encoder, demo_cache, tiny_suite, tmp_path, head):
    cfg = dict(steps=12, batch_size=16, lr=1e-3, warmup_steps=2, checkpoint_every=5, progress=False)

    def run(steps_first: int | None):
        buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=3, root=demo_cache)
        part = buffers.partition(0)
        policy = _noisy_policy(encoder, tiny_suite, part, head)
        ckpt = tmp_path / f"resume{steps_first}{head}.pt"
        if steps_first is not None:  # an interrupted run: killed one step after its checkpoint at 10
            with pytest.raises(KeyboardInterrupt):
                BCTrainer(policy, BCConfig(**cfg), checkpoint=ckpt).fit(_Stop(part, steps_first))
            buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=3, root=demo_cache)
            part = buffers.partition(0)
            policy = _noisy_policy(encoder, tiny_suite, part, head)
        trainer = BCTrainer(policy, BCConfig(**cfg), checkpoint=ckpt)
        assert trainer.step == (0 if steps_first is None else 10)
        trainer.fit(part)
        return policy.state_dict()

    whole, resumed = run(None), run(11)
    assert whole.keys() == resumed.keys()
    tensors = [k for k, v in whole.items() if isinstance(v, torch.Tensor)]
    assert any(k.endswith("weight") for k in tensors)
    assert all(torch.equal(whole[k], resumed[k]) for k in tensors), "a resumed run drew other batches"


def _noisy_policy(encoder, suite, part, head="mlp"):
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, encoder, (), action_dim=7, horizon=4, width=32,
                         depth=1, obs_noise=0.1, head=head, diffusion_sample_steps=2)  # noise: the resume must restore torch's RNG too
    fit_normalization(policy, part, encoder, actions=True)
    return policy


class _Stop:
    """A partition that raises after ``n`` batches: a run killed between two checkpoints."""

    def __init__(self, part, n: int):
        self.part, self.n, self.generator = part, n, part.generator

    def sample(self, batch_size: int):
        if self.n == 0:
            raise KeyboardInterrupt
        self.n -= 1
        return self.part.sample(batch_size)


def test_the_loss_follows_normalisation_loaded_after_it_was_built(encoder, demo_cache, tiny_suite):
    buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=0, root=demo_cache)
    part = buffers.partition(0)
    fitted = _policy(encoder, tiny_suite, ())
    fit_normalization(fitted, part, encoder, actions=True)
    blank = _policy(encoder, tiny_suite, ())  # no entries registered, identity statistics
    trainer = BCTrainer(blank, BCConfig(progress=False))
    stale = trainer.loss  # built before the tables are loaded
    blank.load_state_dict(fitted.state_dict())
    fitted.eval(), blank.eval()
    batch = part.sample(8).tensordicts[0]
    assert trainer.loss is not stale
    reference = BCTrainer(fitted, BCConfig(progress=False)).loss
    assert torch.equal(trainer.loss(batch.clone())["loss_bc"], reference(batch.clone())["loss_bc"])
    assert trainer.loss is trainer.loss  # rebuilt only when a buffer changed


def test_one_shot_keypose_session_learns_pickcube_on_unseen_seeds(encoder, demo_cache, tiny_suite):
    """The 1-shot session's data (one PickCube demo) and the recipes' key-pose policy (the scene
    seen from the gripper, chosen templates, the progress rule), a few hundred BC steps, then
    evaluation seeds no demo came from: the cube must be placed in at least one of them."""
    from topic_rl.data.buffers import ActionTargets
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.fsail.stream import FSAILStream

    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=ActionTargets("keypose", 1),
                         root=demo_cache)
    part = stream.session(1).partition  # PickCube, one demo
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, encoder, [], action_dim=7, horizon=1, width=64, depth=2,
                         action="keypose", obs_noise=0.1, positions="tcp")
    fit_normalization(policy, part, encoder, actions=True)
    BCTrainer(policy, BCConfig(steps=300, batch_size=64, lr=1e-3, warmup_steps=20, progress=False)).fit(part)
    task = tiny_suite.task("PickCube")
    evaluator = Evaluator(tiny_suite, EvalConfig(episodes=2, num_workers=1, action="keypose", steps_per_chunk=1,
                                                 temporal_ensemble=False, progress=False))
    seeds = evaluator.seeds(task, 0)
    assert not set(seeds) & set(part.task_buffer("PickCube")[:]["seed"].tolist())
    success = evaluator.run_episodes(policy, task, seeds)
    assert success.any(), success


@pytest.mark.slow
def test_bc_on_two_pickcube_demos_succeeds_in_closed_loop(encoder, demo_cache, tiny_suite):
    """A few hundred BC steps on the 2 tiny PickCube demos, then those demos' initial states
    in the simulator: the dense policy must grasp and place the cube at least once."""
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.fsail.stream import FSAILStream

    stream = FSAILStream(tiny_suite, shots=2, seed=0, horizon=8, root=demo_cache)
    part = stream.session(1).partition  # PickCube, both demos
    obs = [part.task_buffer("PickCube")[:]["observation"]]
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, encoder, obs[0].keys(True, True), action_dim=7,
                         horizon=8, width=64, depth=2)
    state_tokenizer(policy).fit_normalization(obs)
    BCTrainer(policy, BCConfig(steps=400, batch_size=64, lr=1e-3, warmup_steps=20, progress=False)).fit(part)
    task = tiny_suite.task("PickCube")
    seeds = sorted(set(part.task_buffer("PickCube")[:]["seed"].tolist()))
    evaluator = Evaluator(tiny_suite, EvalConfig(num_workers=1, temporal_ensemble=True, progress=False))
    success = evaluator.run_episodes(policy, task, seeds * 2)
    assert success.any(), success


def test_action_normalization_fits_on_the_partition_and_the_loss_counts_in_its_units(
        encoder, demo_cache, tiny_suite):
    buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=0, root=demo_cache)
    part = buffers.partition(0)
    policy = _policy(encoder, tiny_suite, ())
    fit_normalization(policy, part, encoder, actions=True)
    actions = torch.cat([part.task_buffer(t)[:]["action"] for t in part.task_names])
    head = action_head(policy)
    assert torch.allclose(head.action_loc, actions.mean(0))
    assert torch.allclose(head.action_scale, actions.std(0).clamp_min(1e-2))
    assert state_tokenizer(policy).names  # the partition's state entries are registered

    loss = NormalizedActionLoss(head, "l1")
    pred, target = torch.randn(5, 4, 7), torch.randn(5, 4, 7)
    assert torch.allclose(loss(pred, target), (pred - target).abs() / head.action_scale)
    with pytest.raises(ValueError, match="loss_function must be one of"):
        NormalizedActionLoss(head, "huber")
