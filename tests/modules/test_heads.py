import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from topic_rl.continual.trainer import DiffusionChunkLoss, make_bc_loss
from topic_rl.modules.heads import DiffusionChunkHead, timestep_embedding
from topic_rl.modules.policy import backbone, make_policy, policy_weights


class _Tokens(torch.nn.Module):
    """obs [B, 1] -> one feature token [B, 1, C] and its mask."""

    def __init__(self, width: int):
        super().__init__()
        self.proj = torch.nn.Linear(1, width)

    def forward(self, obs):
        return self.proj(obs).unsqueeze(-2), torch.ones(*obs.shape[:-1], 1, dtype=torch.bool)


def _toy_policy(head):
    return TensorDictSequential(
        TensorDictModule(_Tokens(head.cond_norm.normalized_shape[0]), in_keys=["obs"],
                         out_keys=[("features", "x"), ("features", "mask")]),
        TensorDictModule(head, in_keys=[("features", "x"), ("features", "mask")], out_keys=["action_chunk"]))


def test_diffusion_head_shapes_and_seeded_sampling():
    torch.manual_seed(0)
    head = DiffusionChunkHead(16, horizon=4, action_dim=3, hidden=32, sample_steps=5).eval()
    feats, mask = torch.randn(6, 5, 16), torch.ones(6, 5, dtype=torch.bool)
    torch.manual_seed(1)
    a = head(feats, mask)
    torch.manual_seed(1)
    b = head(feats, mask)
    c = head(feats, mask)  # other noise: another sample
    assert a.shape == (6, 4, 3) and torch.equal(a, b) and not torch.allclose(a, c)
    with pytest.raises(ValueError, match="sample_steps must be in"):
        DiffusionChunkHead(16, 4, 3, train_steps=30, sample_steps=40)
    with pytest.raises(ValueError, match="train_steps must be more than 20"):  # a beta of 1 or more
        DiffusionChunkHead(16, 4, 3, train_steps=20, sample_steps=5)
    alpha_bar = DiffusionChunkHead(16, 4, 3, train_steps=21).ddpm.alphas_cumprod
    assert alpha_bar[0] > 0.99 and 0 < alpha_bar[-1] < 1e-3  # from clean to pure noise


def test_timestep_embedding_tells_levels_apart():
    emb = timestep_embedding(torch.tensor([[0.0], [1.0], [99.0]]), 64)
    assert emb.shape == (3, 64) and torch.cdist(emb, emb)[~torch.eye(3, dtype=torch.bool)].min() > 0.5


def test_diffusion_head_learns_both_modes_of_bimodal_demos():
    """Demos that go either way from the same state (a whole chunk of +1 or of -1): the
    diffusion head samples both (a deterministic head can give only one answer)."""
    torch.manual_seed(0)
    n = 512
    obs = torch.zeros(n, 1)
    target = ((torch.randint(0, 2, (n, 1, 1)) * 2 - 1).float()).expand(n, 2, 1).contiguous()
    data = TensorDict({"obs": obs, "action_chunk": target, "action_is_pad": torch.zeros(n, 2, dtype=torch.bool)},
                      batch_size=[n])
    diffusion = _toy_policy(DiffusionChunkHead(8, horizon=2, action_dim=1, hidden=64, blocks=2, sample_steps=10))
    loss = make_bc_loss(diffusion)
    assert isinstance(loss, DiffusionChunkLoss)
    opt = torch.optim.Adam(diffusion.parameters(), lr=2e-3)
    for _ in range(800):
        batch = data[torch.randint(0, n, (128,))]
        opt.zero_grad()
        loss(batch)["loss_bc"].backward()
        opt.step()
    diffusion.eval()
    with torch.no_grad():
        samples = diffusion(TensorDict({"obs": torch.zeros(200, 1)}, batch_size=[200]))["action_chunk"]
    near_plus = ((samples - 1).abs() < 0.25).all(-1).all(-1).float().mean()
    near_minus = ((samples + 1).abs() < 0.25).all(-1).all(-1).float().mean()
    assert near_plus > 0.25 and near_minus > 0.25 and near_plus + near_minus > 0.75, (near_plus, near_minus)


def test_diffusion_policy_loss_trains_backbone_and_head_and_splits_r_w():
    from topic_rl.modules.text import FrozenTextEncoder

    entries = [("agent", "qpos"), ("extra", "tcp_pose")]
    torch.manual_seed(0)
    policy = make_policy(["pick up the cube", "push the cube"], FrozenTextEncoder(), entries,
                         action_dim=7, horizon=4, width=32, depth=1, head="diffusion",
                         diffusion_sample_steps=3)
    td = TensorDict({"observation": {"agent": {"qpos": torch.randn(5, 9)}, "extra": {"tcp_pose": torch.randn(5, 7)}},
                     "instruction": torch.zeros(5, dtype=torch.long),
                     "action_chunk": torch.randn(5, 4, 7), "action_is_pad": torch.zeros(5, 4, dtype=torch.bool)},
                    batch_size=[5])
    make_bc_loss(policy, "l1")(td)["loss_bc"].backward()
    head = policy_weights(policy).module
    assert isinstance(head, DiffusionChunkHead)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    grads = [p.grad for p in backbone(policy).parameters() if p.requires_grad]
    assert grads and any(g is not None and g.abs().sum() > 0 for g in grads)
    r = {id(p) for p in backbone(policy).parameters()}
    w = {id(p) for p in head.parameters()}
    assert not (r & w) and r | w == {id(p) for p in policy.parameters()}
    assert policy.eval()(td.clone())["action_chunk"].shape == (5, 4, 7)
    with pytest.raises(ValueError, match="policy head must be one of"):
        make_policy(["x"], FrozenTextEncoder(), entries, action_dim=7, head="gmm")
    with pytest.raises(ValueError, match="loss_function must be one of"):
        make_bc_loss(policy, "huber")

    # the head is built last: the same seed gives the same backbone whatever the head
    torch.manual_seed(0)
    plain = make_policy(["pick up the cube", "push the cube"], FrozenTextEncoder(), entries,
                        action_dim=7, horizon=4, width=32, depth=1)
    pairs = list(zip(backbone(plain).parameters(), backbone(policy).parameters()))
    assert pairs and all(torch.equal(a, b) for a, b in pairs)
