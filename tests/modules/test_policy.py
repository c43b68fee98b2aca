import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from topic_rl.modules.heads import ChunkActionHead
from topic_rl.modules.policy import backbone, make_policy, policy_weights, state_tokenizer
from topic_rl.modules.text import FrozenTextEncoder
from topic_rl.modules.tokenizers import StateDictTokenizer
from topic_rl.modules.transformer import MultiViewTransformer

ENTRIES = [("agent", "qpos"), ("agent", "qvel"), ("extra", "tcp_pose"), ("extra", "is_grasped")]
INSTRUCTIONS = ["push the cube to the goal", "pick up the cube", "stack the red cube"]


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _obs(b=4):
    return TensorDict({"agent": {"qpos": torch.randn(b, 9), "qvel": torch.randn(b, 9)},
                       "extra": {"tcp_pose": torch.randn(b, 7), "is_grasped": torch.zeros(b, dtype=torch.bool)}},
                      batch_size=[b])


def _batch(instruction, b=4):
    return TensorDict({"observation": _obs(b), "instruction": torch.full((b,), instruction)}, batch_size=[b])


@pytest.fixture(scope="module")
def policy(encoder):
    torch.manual_seed(0)
    return make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, horizon=8, width=32, depth=2, heads=4)


def test_keys_and_shapes(policy):
    td = policy(_batch(0))
    assert td["action_chunk"].shape == (4, 8, 7)
    assert td["language", "tokens"].shape[:2] == (4, 16) and td["language", "tokens"].shape[-1] == 32
    assert td["obs_tokens", "tokens"].shape == (4, len(ENTRIES), 32)
    assert td["features", "x"].shape == (4, 16 + len(ENTRIES), 32)


def test_instruction_changes_action(policy):
    batch = _batch(0)
    other = batch.clone().set("instruction", torch.full((4,), 2))
    assert not torch.allclose(policy(batch)["action_chunk"], policy(other)["action_chunk"])


def test_new_task_entries_need_no_new_parameters(encoder, policy):
    tokenizer = state_tokenizer(policy)
    before = sum(p.numel() for p in tokenizer.parameters())
    tokenizer.register_names([("extra", "peg_pose")], encoder)
    obs = _obs().set(("extra", "peg_pose"), torch.randn(4, 7))
    tokens, mask = tokenizer(obs)
    assert tokens.shape[1] == len(ENTRIES) + 1 and mask.all()
    assert sum(p.numel() for p in tokenizer.parameters()) == before
    with pytest.raises(KeyError, match="register_observations"):
        tokenizer(_obs().set(("extra", "never_seen"), torch.randn(4, 3)))


def test_an_entry_wider_than_max_entry_dim_becomes_named_parts(encoder):
    torch.manual_seed(0)
    tok = StateDictTokenizer(8, max_entry_dim=4)
    obs = TensorDict({"agent": {"qpos": torch.randn(16, 9) * 3 + 1}, "extra": {"tcp_pose": torch.randn(16, 2)}},
                     batch_size=[16])
    tok.register_observations([obs], encoder)
    assert set(tok.names) == {"agent qpos part 1", "agent qpos part 2", "agent qpos part 3", "extra tcp pose"}
    tok.fit_normalization([obs])
    part3 = tok.names["agent qpos part 3"]  # the 9th number, then padding
    assert torch.allclose(tok.value_mean[part3, 0], obs["agent", "qpos"][:, 8].mean())
    assert (tok.value_mean[part3, 1:] == 0).all()
    tokens, mask = tok(obs)
    assert tokens.shape == (16, 4, 8) and mask.all()
    # each part's token sees its own numbers only
    changed = obs.clone()
    changed["agent", "qpos"][:, 8] += 1.0
    moved = (tok(changed)[0] - tokens).abs().amax((0, 2)) > 0
    assert moved.tolist() == [False, False, True, False]
    # a narrow entry's token is the one-token formula, unchanged by the splitting
    i = tok.names["extra tcp pose"]
    value = (torch.nn.functional.pad(obs["extra", "tcp_pose"], (0, 2)) - tok.value_mean[i]) / tok.value_std[i]
    assert torch.allclose(tokens[:, 3], tok.value_proj(value) + tok.name_proj(tok.name_table[i]))
    wider = obs.clone().set(("agent", "qpos"), torch.randn(16, 13))  # a fourth part nobody registered
    with pytest.raises(KeyError, match="agent qpos part 4"):
        tok(wider)


def test_draw_svg_observation_tokenizes(encoder):
    """DrawSVG's stroke vertices and offsets (81 numbers each) exceed the recipes' max_entry_dim=32."""
    from topic_rl.envs import load_suite
    from topic_rl.envs.factory import make_env

    suite = load_suite("envs/fsail15.yaml")
    env = make_env(suite.task("DrawSVG"), suite)
    obs = env.reset(TensorDict({"episode_seed": torch.tensor(1_000_000)}, batch_size=[]))["observation"]
    env.close()
    assert obs["extra", "tcp_to_verts_pos"].numel() > 32
    tok = StateDictTokenizer(16, max_entry_dim=32)
    tok.register_observations([obs], encoder)
    tokens, mask = tok(obs)
    n_tokens = sum(-(-obs.get(k).numel() // 32) for k in obs.keys(True, True))
    assert tokens.shape == (n_tokens, 16) and mask.all() and torch.isfinite(tokens).all()


@pytest.mark.parametrize("positions", ["world", "tcp"])
def test_without_joint_velocities_the_tokens_do_not_depend_on_qvel(encoder, positions):
    obs = TensorDict({"agent": {"qpos": torch.randn(2, 9), "qvel": torch.randn(2, 9)},
                      "extra": {"tcp_pose": torch.randn(2, 7), "goal_pos": torch.randn(2, 3)}}, [2])
    moving = obs.clone()
    moving["agent", "qvel"] = torch.randn(2, 9) * 3
    for joint_velocities in (True, False):
        torch.manual_seed(0)
        tok = StateDictTokenizer(16, max_entry_dim=32, positions=positions, joint_velocities=joint_velocities)
        tok.register_observations([obs], encoder)
        tok.fit_normalization([obs])
        same = torch.allclose(tok(obs)[0], tok(moving)[0])
        assert same == (not joint_velocities)
    assert not torch.equal(obs["agent", "qvel"], torch.zeros(2, 9))  # the caller's entry is not written


def test_prompt_tokens_change_the_output():
    torch.manual_seed(0)
    mvte = MultiViewTransformer(width=16, depth=1, heads=2)
    lang, obs = torch.randn(2, 3, 16), torch.randn(2, 4, 16)
    m, k = torch.ones(2, 3, dtype=torch.bool), torch.ones(2, 4, dtype=torch.bool)
    plain, _, no_prompts = mvte(lang, m, obs, k)
    prompted, _, p_hat = mvte(lang, m, obs, k, prompts=torch.randn(2, 5, 16))
    assert no_prompts.shape == (2, 0, 16) and p_hat.shape == (2, 5, 16)
    assert plain.shape == prompted.shape and not torch.allclose(plain, prompted)


def test_padding_is_ignored():
    torch.manual_seed(0)
    mvte = MultiViewTransformer(width=16, depth=1, heads=2).eval()
    head = ChunkActionHead(16, horizon=2, action_dim=3).eval()
    lang, obs = torch.randn(1, 3, 16), torch.randn(1, 2, 16)
    mask = torch.tensor([[True, True, False]])
    k = torch.ones(1, 2, dtype=torch.bool)
    garbage = lang.clone()
    garbage[0, 2] = 100.0  # a padded position's value must not matter
    a = head(*mvte(lang, mask, obs, k)[:2])
    b = head(*mvte(garbage, mask, obs, k)[:2])
    assert torch.allclose(a, b, atol=1e-5)


def test_backbone_and_weights_split_every_parameter_once(policy):
    r = {id(p) for p in backbone(policy).parameters()}
    w = {id(p) for p in policy_weights(policy).parameters()}
    every = [id(p) for p in policy.parameters()]
    assert r and w and not (r & w)
    assert sorted(r | w) == sorted(set(every)) and len(every) == len(set(every))
    assert isinstance(policy_weights(policy).module, ChunkActionHead)


def test_prompt_slot(encoder):
    prompts = TensorDictModule(lambda x: torch.randn(x.shape[0], 5, 32), in_keys=["instruction"],
                               out_keys=["prompts"])
    policy = make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, width=32, depth=1,
                         prompt_key="prompts")
    td = TensorDictSequential(prompts, policy)(_batch(1))
    assert td["features", "prompts"].shape == (4, 5, 32)
    assert td["action_chunk"].shape == (4, 8, 7)


def test_policy_on_real_demo_batches_with_torchrl_bcloss(encoder, demo_cache, tiny_suite):
    from torchrl.objectives import BCLoss

    from topic_rl.data.buffers import build_session_buffers

    buffers = build_session_buffers(tiny_suite, shots=1, horizon=4, seed=0, root=demo_cache)
    batch = buffers.sample(0, 64)
    entries = set()
    for task_batch in batch.tensordicts:
        entries |= set(task_batch["observation"].keys(True, True))
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, encoder, entries, action_dim=7, horizon=4,
                         width=32, depth=1)
    loss = BCLoss(policy, loss_function="l1")
    loss.set_keys(action="action_chunk", pad_mask="action_is_pad")
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    fixed = [td.clone() for td in batch.tensordicts]  # tasks have different state entries

    def total():
        return sum(loss(td)["loss_bc"] for td in fixed) / len(fixed)

    first = total().item()
    for _ in range(60):
        opt.zero_grad()
        total().backward()
        opt.step()
    assert total().item() < 0.7 * first


def test_normalization_fits_once_and_survives_state_dict(encoder):
    tok = StateDictTokenizer(8, max_entry_dim=10)
    tok.register_names(ENTRIES, encoder)
    obs = _obs(64)
    obs["agent", "qpos"] = obs["agent", "qpos"] * 5 + 3
    assert tok.fit_normalization([obs]) == sorted({"agent qpos", "agent qvel", "extra tcp pose",
                                                   "extra is grasped"})
    i = tok.names["agent qpos"]
    assert torch.allclose(tok.value_mean[i, :9], obs["agent", "qpos"].mean(0), atol=1e-5)
    assert tok.fit_normalization([_obs(8)]) == []  # fitted entries keep their statistics
    clone = StateDictTokenizer(8, max_entry_dim=10)
    clone.load_state_dict(tok.state_dict())
    assert clone.names == tok.names
    a, _ = tok(obs)
    b, _ = clone(obs)
    assert torch.allclose(a, b)


def test_registered_name_table_does_not_depend_on_the_order_names_arrive_in(encoder):
    # a run registers a set of a new task's entries, whose order changes with PYTHONHASHSEED
    tokenizers = [StateDictTokenizer(8, max_entry_dim=10) for _ in range(2)]
    tokenizers[0].register_names(ENTRIES, encoder)
    tokenizers[1].register_names(ENTRIES[::-1], encoder)
    a, b = tokenizers
    assert a.names == b.names and list(a.names) == sorted(a.names)
    assert torch.equal(a.name_table, b.name_table)


def test_chunk_head_pools_only_valid_tokens():
    from topic_rl.modules.heads import ChunkActionHead

    torch.manual_seed(0)
    head = ChunkActionHead(8, horizon=2, action_dim=3)
    x = torch.randn(2, 5, 8)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    out = head(x, mask)
    assert out.shape == (2, 2, 3)
    x2 = x.clone()
    x2[1, 2:] = 100.0  # padded positions change nothing
    assert torch.allclose(head(x2, mask)[1], out[1])
    x2[0, 2:] = 100.0  # valid ones do
    assert not torch.allclose(head(x2, mask)[0], out[0])


def test_action_normalization_maps_head_output_to_the_action_space():
    torch.manual_seed(0)
    head = ChunkActionHead(8, horizon=2, action_dim=3)
    x, mask = torch.randn(4, 5, 8), torch.ones(4, 5, dtype=torch.bool)
    raw = head(x, mask)  # identity until fitted
    actions = torch.tensor([[0.1, -1.0, 5.0], [0.3, 1.0, 5.0], [0.2, 0.0, 5.0]])
    head.fit_action_normalization(actions, min_std=0.5)
    assert torch.allclose(head.action_loc, torch.tensor([0.2, 0.0, 5.0]))
    assert torch.allclose(head.action_scale, torch.tensor([0.5, 1.0, 0.5]))  # floored at min_std
    assert torch.allclose(head(x, mask), raw * head.action_scale + head.action_loc)

    clone = ChunkActionHead(8, horizon=2, action_dim=3)
    clone.load_state_dict(head.state_dict())  # the statistics travel with the weights
    assert torch.equal(clone(x, mask), head(x, mask))
    assert set(dict(head.named_buffers())) == {"action_loc", "action_scale"}
    assert not any("action_" in k for k, _ in head.named_parameters())  # not policy weights
    with pytest.raises(ValueError, match="dimension 3"):
        head.fit_action_normalization(torch.zeros(5, 4))


def test_weights_of_and_load_weights_leave_buffers_alone():
    from topic_rl.modules.policy import load_weights, weights_of

    torch.manual_seed(0)
    head = ChunkActionHead(8, horizon=2, action_dim=3)
    head.fit_action_normalization(torch.randn(10, 3))
    w = weights_of(head)
    assert set(w.keys(True, True)) == {tuple(k.split(".")) for k, _ in head.named_parameters()}
    other = ChunkActionHead(8, horizon=2, action_dim=3)
    other.fit_action_normalization(torch.randn(10, 3))
    stats = other.action_loc.clone()
    load_weights(other, 2 * w)
    assert all(torch.equal(p, 2 * dict(head.named_parameters())[k]) for k, p in other.named_parameters())
    assert torch.equal(other.action_loc, stats)  # a merge of weights never rescales the statistics
    with pytest.raises(ValueError, match="do not fit"):
        load_weights(ChunkActionHead(8, horizon=2, action_dim=3, hidden=16), w)  # other shapes
    with pytest.raises(ValueError, match="do not fit"):
        load_weights(ChunkActionHead(8, horizon=2, action_dim=3), w.exclude(next(iter(w.keys(True, True)))))


def test_weight_scopes_nest_and_name_the_right_blocks(policy):
    from topic_rl.modules.policy import policy_weight_names

    head, block, every = (set(policy_weight_names(policy, s)) for s in ("head", "head+last_block", "all"))
    assert head == {"module.4." + n for n, _ in policy_weights(policy).named_parameters()}
    assert head < block < every == {n for n, _ in policy.named_parameters()}
    extra = block - head
    assert extra and all(".encoder.layers.1." in n or ".module.norm." in n for n in extra)  # depth 2: block 1
    assert not any(".encoder.layers.0." in n for n in block)
    with pytest.raises(ValueError, match="weight scope"):
        policy_weight_names(policy, "everything")


def test_assign_weights_copies_a_subset_and_refuses_what_does_not_fit(encoder):
    from topic_rl.modules.policy import assign_weights, policy_weight_names, weights_of

    torch.manual_seed(0)
    policy = make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, horizon=8, width=32, depth=2)
    names = policy_weight_names(policy, "head+last_block")
    before = weights_of(policy)
    w = weights_of(policy, names)
    assign_weights(policy, 0.5 * w)
    after = dict(policy.named_parameters())
    for name, value in before.flatten_keys(".").items():
        expected = 0.5 * value if name in names else value
        assert torch.equal(after[name], expected), name
    with pytest.raises(ValueError, match="does not exist"):
        assign_weights(policy, TensorDict({"nope": torch.zeros(1)}, []))
    bad = w.clone()
    bad["module", "4", "module", "mlp", "1", "bias"] = torch.zeros(3)
    with pytest.raises(ValueError, match="is \\(256,\\)"):
        assign_weights(policy, bad)


def test_per_task_weights_run_each_sample_with_its_tasks_weights(encoder):
    from topic_rl.modules.policy import PerTaskWeights, policy_weight_names, weights_of

    torch.manual_seed(0)
    policy = make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, horizon=8, width=32, depth=2)
    names = policy_weight_names(policy, "head+last_block")
    own = weights_of(policy)
    w0, w1 = weights_of(policy, names), weights_of(policy, names).apply(lambda x: x + 0.1 * torch.randn_like(x))
    task_of = TensorDictModule(lambda i: (i > 0).long(), in_keys=["instruction"], out_keys=["task_index"])
    tasked = TensorDictSequential(task_of, *policy.module)
    batch = torch.cat([_batch(0, 3), _batch(1, 2)])
    with pytest.raises(ValueError, match="task_module"):
        PerTaskWeights(tasked, policy, [w0, w1])
    out = PerTaskWeights(tasked, policy, [w0, w1], task_module=task_of)(batch.clone())
    assert out["task_index"].tolist() == [0, 0, 0, 1, 1]
    alone0 = PerTaskWeights(tasked, policy, w0)(batch[:3].clone())["action_chunk"]
    alone1 = PerTaskWeights(tasked, policy, w1)(batch[3:].clone())["action_chunk"]
    torch.testing.assert_close(out["action_chunk"], torch.cat([alone0, alone1]))
    assert not torch.allclose(alone1, policy(batch[3:].clone())["action_chunk"])  # w1 acted, not the policy's own
    assert all(torch.equal(p, own.flatten_keys(".")[n]) for n, p in policy.named_parameters())  # swapped back


def test_dropout_draws_only_in_training_and_keeps_the_initial_weights(encoder):
    torch.manual_seed(0)
    plain = make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, horizon=8, width=32, depth=2, heads=4)
    torch.manual_seed(0)
    dropped = make_policy(INSTRUCTIONS, encoder, ENTRIES, action_dim=7, horizon=8, width=32, depth=2,
                          heads=4, dropout=0.5)
    assert len(list(plain.parameters())) == len(list(dropped.parameters()))
    for (name, a), b in zip(plain.named_parameters(), dropped.parameters()):
        assert torch.equal(a, b), name
    batch = _batch(1)
    dropped.train()
    first, second = dropped(batch.clone())["action_chunk"], dropped(batch.clone())["action_chunk"]
    assert not torch.allclose(first, second)
    dropped.eval()
    with torch.no_grad():
        assert torch.equal(dropped(batch.clone())["action_chunk"], plain.eval()(batch.clone())["action_chunk"])
