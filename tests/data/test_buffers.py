import pytest
import torch
from tensordict import TensorDict

from topic_rl.data.buffers import (
    PartitionLockedError,
    SessionReplayBuffers,
    add_action_chunks,
    build_session_buffers,
    draw_shots,
)


def _demo(lengths, adim=2):
    n = sum(lengths)
    episode = torch.cat([torch.full((n_,), i) for i, n_ in enumerate(lengths)])
    action = torch.arange(n * adim, dtype=torch.float32).reshape(n, adim)
    return TensorDict({"observation": torch.randn(n, 3), "action": action, "episode": episode},
                      batch_size=[n])


def test_action_chunks_pad_at_episode_end():
    td = add_action_chunks(_demo([3, 2]), horizon=3, action_dim=4)
    assert td["action_chunk"].shape == (5, 3, 4)
    # step 1 of episode 0: actions 1, 2, then padded (episode ends at index 2)
    assert torch.equal(td["action_is_pad"][1], torch.tensor([False, False, True]))
    assert torch.equal(td["action_chunk"][1, 2], td["action"][2])  # last action repeated
    assert torch.equal(td["action_is_pad"][3], torch.tensor([False, False, True]))
    assert torch.equal(td["action_is_pad"][4], torch.tensor([False, True, True]))
    assert torch.equal(td["action_chunk"][3, 0], td["action"][3])  # never crosses into ep 0
    assert (td["action_chunk"][..., 2:] == 0).all()  # zero-padded to the shared width


def test_balanced_sampling_and_lock():
    buffers = SessionReplayBuffers(horizon=4, seed=0)
    buffers.add_session(0, {"a": _demo([10, 10]), "b": _demo([3])}, {"a": 5, "b": 9})
    buffers.add_session(1, {"c": _demo([4])}, {"c": 11})
    held = buffers.partition(0).task_buffer("a")  # a reference kept past the lock
    batch = buffers.sample(0, 64)
    assert batch.batch_size == torch.Size([2, 32])
    assert (batch["instruction"][0] == 5).all() and (batch["instruction"][1] == 9).all()
    assert batch["action_chunk"].shape == (2, 32, 4, 2)
    buffers.lock(0)
    assert buffers.locked(0) and not buffers.locked(1)
    with pytest.raises(PartitionLockedError, match="session 0's demos are no longer accessible"):
        buffers.sample(0, 8)
    with pytest.raises(PartitionLockedError):
        buffers.partition(0).task_buffer("a")
    with pytest.raises(PartitionLockedError):
        len(buffers.partition(0))
    with pytest.raises(PartitionLockedError, match="task 'a' of session 0"):
        held.sample(4)
    assert buffers.sample(1, 8).batch_size == torch.Size([1, 8])


def test_sampling_is_reproducible():
    def draw(seed):
        b = SessionReplayBuffers(horizon=2, seed=seed)
        b.add_session(0, {"a": _demo([50])}, {"a": 0})
        return b.sample(0, 16)["action"]

    assert torch.equal(draw(3), draw(3))
    assert not torch.equal(draw(3), draw(4))


def test_instruction_index_required_and_batch_at_least_tasks():
    buffers = SessionReplayBuffers(horizon=2)
    with pytest.raises(KeyError, match=r"no instruction index for task\(s\) \['b'\]"):
        buffers.add_session(0, {"a": _demo([5]), "b": _demo([5])}, {"a": 0})
    buffers.add_session(0, {"a": _demo([5]), "b": _demo([5])}, {"a": 0, "b": 1})
    with pytest.raises(ValueError, match="smaller than the session's 2 tasks"):
        buffers.sample(0, 1)


def test_draw_shots():
    assert draw_shots(10, 5, seed=0, session=1) == draw_shots(10, 5, seed=0, session=1)
    assert len(set(draw_shots(10, 5, seed=0, session=1))) == 5
    with pytest.raises(ValueError, match="shots=6"):
        draw_shots(5, 6, seed=0, session=1)


def test_build_session_buffers_from_real_demos(demo_cache, tiny_suite):
    buffers = build_session_buffers(tiny_suite, shots=1, horizon=8, seed=0, root=demo_cache)
    assert buffers.sessions == [0, 1]
    assert buffers.partition(0).task_names == ("PushCube", "PullCube")
    assert buffers.partition(1).num_episodes() == {"PickCube": 1}
    batch = buffers.sample(0, 16)
    assert batch["action_chunk"].shape == (2, 8, 8, 7)
    assert batch["observation", "agent", "qpos"].shape == (2, 8, 9)
    pick = tiny_suite.task("PickCube")
    assert (buffers.sample(1, 4)["instruction"] == pick.instruction_id).all()


def test_missing_demos_name_the_command(tmp_path, tiny_suite):
    from topic_rl.data.store import DemoCacheError

    with pytest.raises(DemoCacheError, match="tools/make_demos.py --suite"):
        build_session_buffers(tiny_suite, shots=1, root=tmp_path)
