import math

import pytest
import torch

from topic_rl.fsail.metrics import compute_metrics, metrics_over_repeats

NAN = float("nan")


def test_metrics_equal_hand_computation():
    # 2 base tasks, then one new task per session
    acc = torch.tensor([
        [0.8, 0.6, NAN, NAN],
        [0.4, 0.6, 0.5, NAN],
        [0.2, 0.4, 0.3, 0.9],
    ])
    m = compute_metrics(acc, intro=[0, 0, 1, 2])
    per_session = [0.7, 0.5, 0.45]
    assert m["per_session_acc"] == pytest.approx(per_session)
    assert m["average_acc"] == pytest.approx(sum(per_session) / 3)
    assert m["final_acc"] == pytest.approx(0.45)
    # forgetting: max before the last session minus the last, over tasks 0..2
    assert m["forgetting"] == pytest.approx(((0.8 - 0.2) + (0.6 - 0.4) + (0.5 - 0.3)) / 3)
    # BWT: last minus right after learning
    assert m["bwt"] == pytest.approx(((0.2 - 0.8) + (0.4 - 0.6) + (0.3 - 0.5)) / 3)
    # FWT (one checkpoint per session): accuracy right after learning each task
    assert m["fwt"] == pytest.approx((0.8 + 0.6 + 0.5 + 0.9) / 4)
    nbt = [(0.8 - 0.4 + 0.8 - 0.2) / 2, (0.0 + 0.2) / 2, 0.5 - 0.3]
    assert m["nbt"] == pytest.approx(sum(nbt) / 3)
    auc = [(0.8 + 0.4 + 0.2) / 3, (0.6 + 0.6 + 0.4) / 3, (0.5 + 0.3) / 2, 0.9]
    assert m["auc"] == pytest.approx(sum(auc) / 4)
    # the new tasks in the session that brought them; the base tasks after the last session
    assert m["new_task_acc"] == pytest.approx((0.5 + 0.9) / 2)
    assert m["base_final_acc"] == pytest.approx((0.2 + 0.4) / 2)


def test_partial_matrix_and_repeats():
    acc = torch.tensor([[0.5, 1.0, NAN]])
    m = compute_metrics(acc, intro=[0, 0, 1])
    assert m["average_acc"] == pytest.approx(0.75) and math.isnan(m["forgetting"])
    assert math.isnan(m["new_task_acc"]) and m["base_final_acc"] == pytest.approx(0.75)
    reps = torch.stack([acc, acc * 0.5])
    r = metrics_over_repeats(reps, intro=[0, 0, 1])
    assert r["average_acc"] == pytest.approx((0.75 + 0.375) / 2)
    assert r["average_acc_std"] == pytest.approx(0.1875)
    with pytest.raises(ValueError, match="no accuracy after it"):
        compute_metrics(torch.tensor([[0.5, NAN]]), intro=[0, 0])
