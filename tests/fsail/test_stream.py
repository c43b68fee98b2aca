import pytest

from topic_rl.data.buffers import PartitionLockedError
from topic_rl.fsail.stream import FSAILStream, MemoryBoundError


def test_stream_yields_sessions_and_locks_earlier_ones(tiny_suite, demo_cache):
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache)
    assert stream.num_sessions == 2
    s0 = stream.session(0)
    assert [t.name for t in s0.new_tasks] == ["PushCube", "PullCube"]
    assert s0.partition.sample(8).shape[:2] == (2, 4)
    s1 = stream.session(1)
    assert [t.name for t in s1.new_tasks] == ["PickCube"]
    assert [t.name for t in s1.seen_tasks] == ["PushCube", "PullCube", "PickCube"]
    assert s1.partition.num_episodes() == {"PickCube": 1}  # one shot
    with pytest.raises(PartitionLockedError):
        s0.partition.sample(8)
    with pytest.raises(PartitionLockedError):
        stream.session(0)  # no going back
    assert s1.memory is None and s1.seen_partitions == ()


def test_replay_memory_is_bounded_and_joint_sees_everything(tiny_suite, demo_cache):
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, memory_per_task=1, root=demo_cache)
    stream.session(0)
    s1 = stream.session(1)
    assert s1.memory.num_episodes() == {"PushCube": 1, "PullCube": 1}  # 2 demos each, 1 kept
    assert s1.memory.sample(8).shape[:2] == (2, 4)
    task = tiny_suite.task("PushCube")
    with pytest.raises(MemoryBoundError, match="already in the replay memory"):
        s1.memory.add(task, 0, None, [0])
    with pytest.raises(MemoryBoundError, match="exceed the declared memory of 1"):
        s1.memory.add(tiny_suite.task("PickCube"), 1, None, [0, 1])

    joint = FSAILStream(tiny_suite, shots=2, seed=0, horizon=4, access="joint", root=demo_cache)
    joint.session(0)
    s1 = joint.session(1)
    assert [p.session for p in s1.seen_partitions] == [0, 1]
    assert s1.seen_partitions[0].sample(4).shape[0] == 2  # session 0 still readable
    with pytest.raises(ValueError, match="shots=3 is not one of"):
        FSAILStream(tiny_suite, shots=3, root=demo_cache)


def test_resumed_stream_draws_the_same_batches(tiny_suite, demo_cache):
    a = FSAILStream(tiny_suite, shots=1, seed=3, horizon=4, memory_per_task=1, root=demo_cache)
    a.session(0).partition.sample(16)  # session 0's draws must not change session 1's
    s1a = a.session(1)
    b = FSAILStream(tiny_suite, shots=1, seed=3, horizon=4, memory_per_task=1, root=demo_cache)
    s1b = b.session(1)  # a resumed run opens session 1 directly
    assert a.memory.kept == b.memory.kept
    assert (s1a.partition.sample(8)["action_chunk"] == s1b.partition.sample(8)["action_chunk"]).all()
    assert (s1a.memory.sample(8)["action_chunk"] == s1b.memory.sample(8)["action_chunk"]).all()


def test_paraphrase_wordings_reach_every_sample_source_but_never_held_out_ones(tiny_suite, demo_cache):
    import torch

    def words(batch):
        return set(torch.cat([td["instruction"].reshape(-1) for td in batch.tensordicts]).tolist())

    push, pull, pick = (tiny_suite.task(n) for n in ("PushCube", "PullCube", "PickCube"))
    plain = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache)
    assert words(plain.session(0).partition.sample(64)) == {push.instruction_id, pull.instruction_id}
    stream = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, memory_per_task=1, root=demo_cache,
                         wordings="paraphrases")
    s0 = stream.session(0)
    wordings = {t.name: {t.instruction_id, *t.paraphrase_ids} for t in (push, pull, pick)}
    assert words(s0.partition.sample(256)) == wordings["PushCube"] | wordings["PullCube"]
    for td in s0.partition.sample(64).tensordicts:  # each task's own wordings only
        name = tiny_suite.task_of_instruction(int(td["instruction"].reshape(-1)[0])).name
        assert set(td["instruction"].reshape(-1).tolist()) <= wordings[name]
    s1 = stream.session(1)
    assert words(s1.partition.sample(64)) == wordings["PickCube"]
    assert words(s1.memory.sample(256)) == wordings["PushCube"] | wordings["PullCube"]
    # the same seed draws the same wordings (they come from the partition's generator)
    again = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache, wordings="paraphrases")
    a = again.session(0).partition.sample(32)
    b = FSAILStream(tiny_suite, shots=1, seed=0, horizon=4, root=demo_cache,
                    wordings="paraphrases").session(0).partition.sample(32)
    assert all((x["instruction"] == y["instruction"]).all() for x, y in zip(a.tensordicts, b.tensordicts))
    with pytest.raises(ValueError, match="wordings must be one of"):
        FSAILStream(tiny_suite, shots=1, root=demo_cache, wordings="eval_paraphrases")
