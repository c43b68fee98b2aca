import pytest
import torch
from tensordict import TensorDict

from topic_rl.continual.ces import TaskRelationGraph, ces_merge


def _w(seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"mlp": {"weight": torch.randn(3, 2, generator=g), "bias": torch.randn(3, generator=g)}}, [])


def test_merge_equals_hand_computation():
    new, prev, base = _w(0), [_w(1), _w(2)], _w(3)
    s = torch.tensor([0.5, -0.25])
    out = ces_merge(new, prev, s, base, lambda1=0.2, lambda2=0.8)
    for key in (("mlp", "weight"), ("mlp", "bias")):
        hand = 0.2 * ((0.5 * prev[0][key] - 0.25 * prev[1][key]) / 2 + new[key]) + 0.8 * base[key]
        assert torch.allclose(out[key], hand)
    only_base = ces_merge(new, prev, s, base, lambda1=0.0, lambda2=1.0)
    assert all(torch.equal(only_base[k], base[k]) for k in base.keys(True, True))
    with pytest.raises(ValueError, match="2 earlier weights but 1 relations"):
        ces_merge(new, prev, s[:1], base)


def test_graph_grows_relations_and_survives_save_load():
    graph = TaskRelationGraph()
    descriptors = [torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 0.0]), torch.tensor([0.0, 0.0, 2.0])]
    for i, d in enumerate(descriptors):
        assert graph.add_node(f"t{i}", d, _w(i)) == i
        assert len(graph) == i + 1
    s = graph.relations(2)
    assert torch.allclose(s, torch.tensor([0.0, 0.0]))
    assert torch.allclose(graph.relations(1), torch.tensor([2 ** -0.5]))
    sim = graph.similarity_matrix()
    assert sim.shape == (3, 3) and torch.allclose(sim.diag(), torch.ones(3))
    merged = graph.merged_weights(1, _w(9))
    hand = 0.2 * (2 ** -0.5 * _w(0)["mlp", "weight"] + _w(1)["mlp", "weight"]) + 0.8 * _w(9)["mlp", "weight"]
    assert torch.allclose(merged["mlp", "weight"], hand)
    with pytest.raises(ValueError, match="already has a node"):
        graph.add_node("t0", descriptors[0], _w(0))

    state = graph.state_dict()
    again = TaskRelationGraph(relation="distance")
    again.load_state_dict(torch.load(_roundtrip(state), weights_only=False))
    assert again.names == graph.names and again.relation == "similarity"
    assert torch.equal(again.merged_weights(2, _w(9))["mlp", "bias"], graph.merged_weights(2, _w(9))["mlp", "bias"])
    soft = TaskRelationGraph(relation="softmax", temperature=0.5)
    for i, d in enumerate(descriptors):
        soft.add_node(f"t{i}", d, _w(i))
    assert torch.allclose(soft.relations(2).sum(), torch.tensor(1.0))


def _roundtrip(obj):
    import io

    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return buf


def test_normalized_merge_is_a_weighted_average():
    w = lambda v: TensorDict({"weight": torch.full((2,), float(v))}, [])  # noqa: E731
    out = ces_merge(w(1), [w(1), w(1)], torch.tensor([1.0, 1.0]), w(1), 0.2, 0.8, normalize=True)
    assert torch.allclose(out["weight"], torch.ones(2))  # equal weights stay equal
    raw = ces_merge(w(1), [w(1), w(1)], torch.tensor([1.0, 1.0]), w(1), 0.2, 0.8)
    assert torch.allclose(raw["weight"], torch.full((2,), 1.2))  # the paper's formula scales up


def test_softmax_relation_needs_a_positive_temperature():
    with pytest.raises(ValueError, match=r"method.options.temperature\) must be positive"):
        TaskRelationGraph("softmax", temperature=0.0)
