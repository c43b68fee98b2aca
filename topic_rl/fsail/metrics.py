"""Continual-learning metrics from the FSAIL accuracy matrix (formulas: ``docs/metrics.md``).

``acc`` is ``[S, N]`` (or ``[R, S, N]`` with evaluation repeats first): ``acc[t, i]`` is the
success rate on task ``i`` after session ``t``, NaN where task ``i`` is not seen yet.
``intro[i]`` is the session that introduces task ``i`` (0 for every base task).

Example:
    >>> import torch
    >>> from topic_rl.fsail.metrics import compute_metrics
    >>> nan = float("nan")
    >>> acc = torch.tensor([[0.8, 0.6, nan], [0.4, 0.6, 0.5]])
    >>> m = compute_metrics(acc, intro=[0, 0, 1])
    >>> round(m["average_acc"], 4), round(m["forgetting"], 4)
    (0.6, 0.2)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

METRICS = ("average_acc", "final_acc", "forgetting", "bwt", "fwt", "nbt", "auc", "new_task_acc", "base_final_acc")


def _nanmean(x: torch.Tensor) -> float:
    x = x[~torch.isnan(x)]
    return float(x.mean()) if x.numel() else float("nan")


def session_accuracy(acc: torch.Tensor) -> torch.Tensor:
    """Per-session accuracy ``[S]``: mean success over the tasks seen by each session."""
    return torch.nanmean(acc, dim=-1)


def compute_metrics(acc: torch.Tensor, intro: Sequence[int]) -> dict:
    """Every metric of one ``[S, N]`` matrix (see module docstring)."""
    acc = torch.as_tensor(acc, dtype=torch.float64)
    if acc.dim() != 2 or acc.shape[1] != len(intro):
        raise ValueError(f"acc must be [sessions, tasks] with {len(intro)} tasks, got {tuple(acc.shape)}")
    sessions = acc.shape[0]
    last = sessions - 1
    intro_t = torch.as_tensor(intro)
    for i, s in enumerate(intro):
        if s < sessions and torch.isnan(acc[s:, i]).any():
            raise ValueError(f"task {i} is seen from session {s} but has no accuracy after it")
    per_session = session_accuracy(acc)
    old = [i for i, s in enumerate(intro) if s < last]  # tasks a later session could make worse
    forgetting = [float(acc[intro[i]:last, i].max() - acc[last, i]) for i in old]
    bwt = [float(acc[last, i] - acc[intro[i], i]) for i in old]
    # LIBERO's FWT/NBT/AUC with one checkpoint per session: task k is learnt in session s_k
    fwt = [float(acc[s, i]) for i, s in enumerate(intro) if s <= last]
    nbt, auc = [], []
    for i, s in enumerate(intro):
        if s > last:
            continue
        after = acc[s + 1:, i]
        if after.numel():
            nbt.append(float((acc[s, i] - after).mean()))
        auc.append(float((acc[s, i] + after.sum()) / (after.numel() + 1)))
    mean = lambda v: sum(v) / len(v) if v else float("nan")  # noqa: E731
    # what a table must show beside Average Acc.: were the new tasks learned, were the base kept
    new = [float(acc[s, i]) for i, s in enumerate(intro) if 0 < s <= last]
    base_final = [float(acc[last, i]) for i, s in enumerate(intro) if s == 0]
    return {
        "per_session_acc": per_session.tolist(),
        "average_acc": float(per_session.mean()),
        "final_acc": float(per_session[-1]),
        "forgetting": mean(forgetting),
        "bwt": mean(bwt),
        "fwt": mean(fwt),
        "nbt": mean(nbt),
        "auc": mean(auc),
        "new_task_acc": mean(new),
        "base_final_acc": mean(base_final),
        "seen_tasks": int((intro_t <= last).sum()),
    }


def metrics_over_repeats(acc: torch.Tensor, intro: Sequence[int]) -> dict:
    """Metrics of each evaluation repeat (``acc [R, S, N]``), then their mean and std."""
    per = [compute_metrics(a, intro) for a in torch.as_tensor(acc)]
    out = {}
    for key in METRICS:
        v = torch.tensor([p[key] for p in per], dtype=torch.float64)
        out[key] = float(v.mean())
        out[f"{key}_std"] = float(v.std(unbiased=False))
    ps = torch.tensor([p["per_session_acc"] for p in per], dtype=torch.float64)
    out["per_session_acc"] = ps.mean(0).tolist()
    out["per_session_acc_std"] = ps.std(0, unbiased=False).tolist()
    return out


def final_improvement(average_acc: float, baseline_average_acc: float) -> float:
    """The paper's "Final Improv.": Average Acc. minus the named baseline's."""
    return average_acc - baseline_average_acc
