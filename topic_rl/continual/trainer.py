"""Behaviour cloning on a session partition: torchrl ``BCLoss``, AdamW, warm-up + cosine.

Batches come from :class:`~topic_rl.data.buffers.SessionPartition` (task-balanced lazy stacks
``[tasks, per_task]``). Tasks have different state entries, so the loss is the mean over the
tasks' sub-batches, each a forward pass of its own. Checkpoints (atomic) hold the policy,
the optimiser, the scheduler, the step, torch's RNG state and the state of the generators the
batches are drawn from, so a run resumed from one trains exactly as an uninterrupted run
would. A checkpoint written under other BC settings (or another ``fingerprint``, e.g. the
policy's configuration) is refused rather than resumed under the new ones.

Example:
    >>> from topic_rl.continual.trainer import BCConfig, BCTrainer  # doctest: +SKIP
    >>> trainer = BCTrainer(policy, BCConfig(steps=2000, batch_size=256))  # doctest: +SKIP
    >>> trainer.fit(buffers.partition(0))  # doctest: +SKIP
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.objectives import BCLoss, DiffusionBCLoss, LossModule
from tqdm import tqdm

from topic_rl.io import atomic_save
from topic_rl.modules.heads import ChunkHead, DiffusionChunkHead
from topic_rl.modules.keypose_head import KeyPoseHead
from topic_rl.modules.policy import ACTION_KEY, action_head, split_at_head, state_tokenizer
from topic_rl.objectives.keypose import KeyPoseLoss


@dataclass
class BCConfig:
    steps: int = 2000
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    loss_function: str = "l1"
    object_shift: float = 0.0  # key poses: each object's own random shift in training (m; 0: off)
    gripper_weight: float = 1.0  # key poses: a wrong gripper's cost in KeyPoseLoss, in units of pose error
    action_norm: bool = True  # base session: fit the head's action normalisation on its data
    checkpoint_every: int = 500
    log_every: int = 50
    progress: bool = True


ELEMENTWISE_LOSSES = {"l1": F.l1_loss, "l2": F.mse_loss, "mse": F.mse_loss, "smooth_l1": F.smooth_l1_loss}


class NormalizedActionLoss:
    """An elementwise BC loss in the head's normalised action units: each action dimension
    counts by its spread in the training data, not by its raw range (the gripper's +-1
    would otherwise outweigh arm deltas of a few hundredths)."""

    def __init__(self, head: ChunkHead, loss_function: str = "l1"):
        if loss_function not in ELEMENTWISE_LOSSES:
            raise ValueError(f"loss_function must be one of {sorted(ELEMENTWISE_LOSSES)}, got {loss_function!r}")
        self.head, self.fn = head, ELEMENTWISE_LOSSES[loss_function]

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        scale = self.head.action_scale  # read at call time: follows a reloaded checkpoint
        return self.fn(pred / scale, target / scale, reduction="none")


class DiffusionChunkLoss(LossModule):
    """BC for a policy ending in a :class:`DiffusionChunkHead`: torchrl's ``DiffusionBCLoss``
    (noise-prediction MSE at a random noise level per sample) on the demo chunk in the head's
    normalised units, conditioned on the head's pooled features.

    ``policy`` is a ``TensorDictSequential`` whose last module is the head (the plain policy
    and every prompted variant are): the modules before it run as usual, with gradients, and
    the head's ``in_keys`` give its condition. Padded chunk steps repeat the episode's last
    action and count as targets (the denoiser must still produce a full chunk there). Writes
    ``loss_bc``, as ``BCLoss`` does.

    Example:
        >>> loss = DiffusionChunkLoss(policy)  # doctest: +SKIP
        >>> loss(batch)["loss_bc"].backward()  # doctest: +SKIP
    """

    def __init__(self, policy: TensorDictSequential):
        super().__init__()
        self.front, self.head_in_keys, self.head = split_at_head(policy, DiffusionChunkHead,
                                                                 "DiffusionChunkLoss")
        self.denoise = DiffusionBCLoss(self.head.actor)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self.front(tensordict.clone(False))
        cond = self.head.condition(*(td.get(k) for k in self.head_in_keys))
        target = self.head.normalize(td.get(ACTION_KEY)).flatten(-2)
        pair = TensorDict({"observation": cond, "action": target}, batch_size=cond.shape[:-1])
        return TensorDict({"loss_bc": self.denoise(pair)["loss_diffusion_bc"]}, batch_size=[])


def make_bc_loss(policy: nn.Module, loss_function: str = "l1", object_shift: float = 0.0,
                 gripper_weight: float = 1.0) -> LossModule:
    """The BC loss of ``policy``'s head: torchrl's ``BCLoss`` on action chunks in normalised
    action units, padded steps excluded, for the deterministic head (``loss_function`` the
    elementwise loss); :class:`DiffusionChunkLoss` for a diffusion head, whose loss is its
    denoising MSE whatever ``loss_function`` says; :class:`~topic_rl.objectives.KeyPoseLoss`
    for a key-pose head (``object_shift``: its per-object augmentation, metres; ``gripper_weight``:
    a wrong gripper's cost against pose error)."""
    if loss_function not in ELEMENTWISE_LOSSES:
        raise ValueError(f"loss_function must be one of {sorted(ELEMENTWISE_LOSSES)}, got {loss_function!r}")
    if isinstance(action_head(policy), KeyPoseHead):
        return KeyPoseLoss(policy, object_shift=object_shift, gripper_weight=gripper_weight)
    if isinstance(action_head(policy), DiffusionChunkHead):
        return DiffusionChunkLoss(policy)
    loss = BCLoss(policy, loss_function=NormalizedActionLoss(action_head(policy), loss_function))
    loss.set_keys(action=ACTION_KEY, pad_mask="action_is_pad")
    return loss


LOSS_WEIGHT_KEY = "loss_weight"  # a task sub-batch's share of the BC loss (set by MixedSource)


def task_batches(batch) -> list:
    """A batch's task sub-batches (the parts of a lazy stack), or ``[batch]`` for a plain one."""
    return list(batch.tensordicts) if hasattr(batch, "tensordicts") else [batch]


def batch_bc_loss(loss: LossModule, batch) -> torch.Tensor:
    """BC loss over a batch's task sub-batches: their mean or, where every sub-batch carries
    ``loss_weight`` (one value per sample, constant within it), their weighted mean."""
    parts = task_batches(batch)
    losses = [loss(td)["loss_bc"] for td in parts]
    if all(LOSS_WEIGHT_KEY in td.keys() for td in parts):
        weights = [float(td[LOSS_WEIGHT_KEY][0]) for td in parts]
        return sum(w * v for w, v in zip(weights, losses)) / sum(weights)
    return sum(losses) / len(losses)


def fit_normalization(policy: nn.Module, partition, encoder=None, actions: bool = False,
                      seed_templates: bool = True) -> None:
    """Fit ``policy``'s normalisation on ``partition``, its training data only.

    Registers the partition's state entries (names embedded by ``encoder``), fits the
    statistics of entries not fitted yet and, with ``actions``, the action head's
    per-dimension action statistics (done once, on the base session). A key-pose head also
    seeds templates for key poses its seeded templates do not cover, in every session
    (``seed_templates=False``: not, for a policy that is not trained on them).
    """
    parts = [partition.task_buffer(t)[:] for t in partition.task_names]
    obs = [td["observation"] for td in parts]
    tokenizer = state_tokenizer(policy)
    if encoder is not None:
        tokenizer.register_observations(obs, encoder)
    tokenizer.fit_normalization(obs)
    head = action_head(policy)
    if actions:
        head.fit_action_normalization(torch.cat([td["action"] for td in parts]))
    if seed_templates and isinstance(head, KeyPoseHead):  # templates at the (new tasks') key poses the seeded ones miss
        head.fit_targets(parts, names=list(partition.task_names))


def sampler_generators(source) -> list[torch.Generator]:
    """The torch generators ``source`` draws its batches from (for a ``MixedSource``, those of
    its sources), each once, in a fixed order: what a checkpoint must hold to resume its draws."""
    found: list[torch.Generator] = []
    for part in getattr(source, "sources", [source]):
        gen = getattr(part, "generator", None)
        if isinstance(gen, torch.Generator) and all(gen is not g for g in found):
            found.append(gen)
    return found


# BCConfig fields that may change between a checkpoint and its resume: they do not change training
RESUMABLE_CHANGES = ("checkpoint_every", "log_every", "progress")


def warmup_cosine(warmup: int, total: int):
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return factor


class CheckpointError(RuntimeError):
    """A checkpoint that does not fit the policy or optimiser it is loaded into."""


class BCTrainer:
    """Train ``params`` (default: every trainable parameter) of ``policy`` by BC.

    ``penalties`` are extra ``LossModule``s (e.g. :class:`~topic_rl.objectives.EWCLoss`)
    whose ``loss_*`` entries are added to the BC loss; ``log_prefix`` names the logged
    scalars (``train/...``, or ``session3/train/...``). ``fingerprint`` (JSON-like) is what
    else the checkpoint must have been written under to be resumed, such as the policy's
    configuration; the BC settings are always checked.
    """

    def __init__(self, policy: nn.Module, cfg: BCConfig, params=None, logger=None,
                 checkpoint: str | Path | None = None, penalties=(), log_prefix: str = "train",
                 log_step_offset: int = 0, fingerprint: dict | None = None):
        self.policy, self.cfg, self.logger = policy, cfg, logger
        self.fingerprint = fingerprint
        self.stats: dict = {}  # the last fit's loss and throughput (kept in the checkpoint)
        self._source = None  # what fit draws from: its generators' states go into the checkpoint
        self._sampler_state: list | None = None  # loaded, applied when fit starts
        self.penalties = list(penalties)
        self.log_prefix, self.log_step_offset = log_prefix, log_step_offset
        self._loss, self._loss_buffers = None, []
        params = [p for p in (params if params is not None else policy.parameters()) if p.requires_grad]
        self.optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.optim, warmup_cosine(cfg.warmup_steps, cfg.steps))
        self.step = 0
        self.checkpoint = Path(checkpoint) if checkpoint else None
        if self.checkpoint is not None and self.checkpoint.is_file():
            self.load(self.checkpoint)

    @property
    def loss(self) -> LossModule:
        """The BC loss, rebuilt whenever a buffer of the policy was replaced (a loaded
        checkpoint, a new task's state entries: the tokenizer's tables grow): torchrl's loss
        keeps the buffers it was built with and swaps them in at every call."""
        buffers = list(self.policy.named_buffers())
        same = len(buffers) == len(self._loss_buffers) and all(
            n == m and b is c for (n, b), (m, c) in zip(buffers, self._loss_buffers))
        if self._loss is None or not same:
            self._loss = make_bc_loss(self.policy, self.cfg.loss_function, self.cfg.object_shift,
                                      self.cfg.gripper_weight)
            self._loss_buffers = buffers
        return self._loss

    def batch_loss(self, batch) -> torch.Tensor:
        loss = batch_bc_loss(self.loss, batch)
        for penalty in self.penalties:
            out = penalty(batch)
            loss = loss + sum(v for k, v in out.items() if k.startswith("loss_"))
        return loss

    def fit(self, partition) -> dict:
        """Train until ``cfg.steps``; returns the last loss and the throughput."""
        self._source = partition
        if self._sampler_state is not None:
            generators = sampler_generators(partition)
            if len(generators) != len(self._sampler_state):
                raise CheckpointError(
                    f"{self.checkpoint}: holds {len(self._sampler_state)} sampler generator states, "
                    f"this run draws from {len(generators)}: it was written for another data source")
            for gen, state in zip(generators, self._sampler_state):
                gen.set_state(state)
            self._sampler_state = None
        if self.step >= self.cfg.steps and self.stats:
            self.policy.eval()
            return dict(self.stats)  # a finished checkpoint: its own figures, nothing retrained
        self.policy.train()
        bar = tqdm(total=self.cfg.steps, initial=self.step, desc="bc", disable=not self.cfg.progress)
        t0, samples, last = time.perf_counter(), 0, float("nan")
        while self.step < self.cfg.steps:
            batch = partition.sample(self.cfg.batch_size)
            loss = self.batch_loss(batch)
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.grad_clip:
                nn.utils.clip_grad_norm_([p for g in self.optim.param_groups for p in g["params"]],
                                         self.cfg.grad_clip)
            self.optim.step()
            self.sched.step()
            self.step += 1
            samples += sum(td.numel() for td in task_batches(batch))  # parts may differ in size
            last = loss.item()
            rate = samples / (time.perf_counter() - t0)
            self.stats = {"loss": last, "samples_per_s": rate}
            bar.update(1)
            bar.set_postfix(loss=f"{last:.4f}", samples_s=f"{rate:.0f}")
            if self.logger is not None and self.step % self.cfg.log_every == 0:
                step = self.log_step_offset + self.step
                self.logger.log_scalar(f"{self.log_prefix}/loss", last, step=step)
                self.logger.log_scalar(f"{self.log_prefix}/samples_per_s", rate, step=step)
            if self.checkpoint is not None and (self.step % self.cfg.checkpoint_every == 0
                                                or self.step == self.cfg.steps):
                self.save(self.checkpoint)
        bar.close()
        self.policy.eval()
        return dict(self.stats) if self.stats else {"loss": last, "samples_per_s": 0.0}

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        generators = sampler_generators(self._source) if self._source is not None else []
        return {"policy": self.policy.state_dict(), "optim": self.optim.state_dict(),
                "sched": self.sched.state_dict(), "step": self.step, "config": asdict(self.cfg),
                "fingerprint": self.fingerprint, "rng": torch.get_rng_state(),
                "sampler_rng": [g.get_state() for g in generators], "stats": dict(self.stats)}

    def save(self, path: str | Path) -> None:
        """Atomic: a checkpoint is either the old one or the new one, never half-written."""
        atomic_save(self.state_dict(), path)

    def _refuse_other_settings(self, path, state: dict) -> None:
        stored = state["config"]
        changed = [f"train.{k}: {stored.get(k)!r} there, {v!r} here" for k, v in asdict(self.cfg).items()
                   if k not in RESUMABLE_CHANGES and stored.get(k) != v]
        if "fingerprint" not in state:
            if self.fingerprint is not None:
                warnings.warn(f"{path}: written before checkpoints kept a fingerprint; resuming it "
                              f"without checking {sorted(self.fingerprint)}", stacklevel=3)
        elif state["fingerprint"] != self.fingerprint:
            changed.append(f"fingerprint: {state['fingerprint']!r} there, {self.fingerprint!r} here")
        if changed:
            raise CheckpointError(
                f"{path}: written under other settings ({'; '.join(changed)}); resuming it would "
                "mix them (a longer run would also restart its learning-rate schedule mid-way): "
                "give this run another folder (e.g. hydra.run.dir=...) or delete the checkpoint")

    def load(self, path: str | Path) -> None:
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except (RuntimeError, EOFError, ValueError) as err:
            raise CheckpointError(f"{path}: unreadable ({str(err).splitlines()[0]}); it may be "
                                  "truncated: delete it to start over") from None
        if not isinstance(state, dict) or not {"config", "policy", "optim", "step"} <= state.keys():
            raise CheckpointError(f"{path}: not a BC trainer checkpoint (a policy state dict?); "
                                  "delete it or point to another")
        self._refuse_other_settings(path, state)
        try:
            self.policy.load_state_dict(state["policy"])
            self.optim.load_state_dict(state["optim"])
        except (RuntimeError, KeyError, ValueError, EOFError) as err:
            raise CheckpointError(
                f"{path}: does not fit this policy/optimiser ({str(err).splitlines()[0]}); "
                "it was written by another model configuration: delete it or point to another"
            ) from None
        self.sched.load_state_dict(state["sched"])
        self.step = int(state["step"])
        torch.set_rng_state(state["rng"])
        # a checkpoint from before generator states were kept resumes with fresh draws, as then
        self._sampler_state = list(state["sampler_rng"]) if "sampler_rng" in state else None
        self.stats = dict(state.get("stats") or {})
