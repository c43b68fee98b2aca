import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from topic_rl.modules.text import FrozenTextEncoder, InstructionTable


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def test_loads_offline_and_is_frozen(encoder, monkeypatch):
    assert encoder.dim == 384
    assert not any(p.requires_grad for p in encoder.model.parameters())
    tok = encoder.tokens("push the cube")
    assert tok.shape[1] == 384 and tok.shape[0] >= 5  # [CLS] push the cube [SEP]
    assert encoder.tokens("push the cube") is tok  # cached, computed once


def test_sentence_embeddings_relate_paraphrases(encoder):
    a, b, c = encoder.encode_sentences(
        ["push the cube to the goal", "slide the block onto the target", "draw a triangle"])
    assert torch.dot(a, b) > torch.dot(a, c)  # a paraphrase is closer than another task


def test_instruction_table_module(encoder):
    table = InstructionTable(["push the cube", "pick up the red cube and lift it high"], encoder,
                             max_tokens=6)
    module = TensorDictModule(table, in_keys=["instruction"],
                              out_keys=[("language", "tokens"), ("language", "mask")])
    td = module(TensorDict({"instruction": torch.tensor([0, 1, 1])}, batch_size=[3]))
    assert td["language", "tokens"].shape == (3, 6, 384)
    assert td["language", "mask"][0].sum() == 5 and td["language", "mask"][1].all()
    assert not torch.equal(td["language", "tokens"][0], td["language", "tokens"][1])
    assert list(dict(table.named_parameters())) == []  # nothing to train
    with pytest.raises(IndexError, match="outside the table of 2"):
        table(torch.tensor([2]))
