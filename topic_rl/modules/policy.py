"""The vision-language transformer policy, assembled from TensorDictModules.

``instruction`` -> frozen instruction tokens -> language projection ┐
``observation`` -> state-dict tokenizer ─────────────────────────────┴> MVTE -> action head
-> ``action_chunk`` ``[*B, H, A]``.

The parameters split cleanly (SPEC: backbone R and policy weights W): :func:`backbone`
holds the tokenizers, the language projection and the MVTE; :func:`policy_weights` is the
action head. Continual-learning strategies freeze R and copy, train and merge W.
:func:`policy_weight_names` widens W by a scope (``"head"`` | ``"head+last_block"`` |
``"all"``); :func:`weights_of` / :func:`assign_weights` copy such a set out and back, and
:class:`PerTaskWeights` runs each sample with its own task's W.

Example:
    >>> from topic_rl.modules.policy import make_policy  # doctest: +SKIP
    >>> policy = make_policy(suite.instructions, encoder, state_entries, action_dim=7)  # doctest: +SKIP
    >>> policy(batch)["action_chunk"].shape  # doctest: +SKIP
    torch.Size([256, 8, 7])
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from topic_rl.modules.heads import HEADS, ChunkActionHead, ChunkHead, DiffusionChunkHead
from topic_rl.modules.keypose_head import KEYPOSE_TEMPLATE_PARAMS, KeyPoseHead, refuse_cameras
from topic_rl.modules.text import FrozenTextEncoder, InstructionTable
from topic_rl.modules.tokenizers import LanguageProjection, RGBDTokenizer, StateDictTokenizer
from topic_rl.modules.transformer import MultiViewTransformer

ACTION_KEY = "action_chunk"
ACTION_SPACES = ("keypose", "dense")


def make_policy(
    instructions: Sequence[str],
    encoder: FrozenTextEncoder,
    state_entries: Iterable[tuple[str, ...] | str],
    *,
    action_dim: int,
    horizon: int = 8,
    width: int = 128,
    depth: int = 3,
    heads: int = 4,
    max_tokens: int = 16,
    max_entry_dim: int = 32,
    obs_noise: float = 0.0,
    cameras: Sequence[str] | None = None,
    image_size: tuple[int, int] = (128, 128),
    patch_size: int = 16,
    head: str = "mlp",
    diffusion_steps: int = 100,
    diffusion_sample_steps: int = 10,
    dropout: float = 0.0,
    positions: str = "world",
    joint_velocities: bool = True,
    action: str = "dense",
    keypose_prototypes: int = 64,
    keypose_anchors: bool | str = "held",
    keypose_min_move: tuple[float, float] | None = (0.005, 0.05),
    keypose_templates: str = "seeded",
    keypose_held_frames: bool = False,
    keypose_toward_frames: bool | str = False,
    prompt_key=None,
) -> TensorDictSequential:
    """Build the policy. ``prompt_key`` names an entry holding prompt tokens ``[*B, n, C]``
    (written by a prompt module placed before the MVTE); ``None`` is the plain policy.

    ``cameras`` switches the observation tokenizer to :class:`RGBDTokenizer` (``rgbd``
    observations, those cameras at ``image_size``); ``state_entries`` are then its
    proprioception entries.

    ``head="mlp"`` is the deterministic :class:`ChunkActionHead`; ``"diffusion"`` the
    :class:`DiffusionChunkHead` (``diffusion_steps`` noise levels in training,
    ``diffusion_sample_steps`` DDIM steps per query). ``dropout`` is the MVTE's dropout rate
    (attention and feed-forward, training only). ``positions`` is the state tokenizer's
    ``positions`` (``"world"``, or ``"tcp"``: the scene seen from the gripper);
    ``joint_velocities=False`` makes it read ``agent/qvel`` as zeros.

    ``action="keypose"`` makes the head a :class:`~topic_rl.modules.keypose_head.KeyPoseHead`:
    ``action_chunk`` is then the next ``horizon`` key poses ``[*B, K, 8]`` (tcp world pose and
    gripper, executed by :class:`~topic_rl.envs.keypose_env.KeyPoseEnv`), each relative to a
    frame of the observation (``keypose_prototypes`` learned offset templates,
    ``keypose_anchors``: may move a held object's frame, ``keypose_min_move``,
    ``keypose_templates``, ``keypose_held_frames`` and ``keypose_toward_frames``: the head's
    ``anchors``, ``min_move``, ``templates``, ``held_frames`` and ``toward_frames``, their
    defaults the recipes'); ``head`` and the diffusion settings are then unused.
    ``"dense"`` (the baseline) predicts ``horizon`` control actions."""
    if action not in ACTION_SPACES:
        raise ValueError(f"policy action must be one of {ACTION_SPACES}, got {action!r}")
    if head not in HEADS:
        raise ValueError(f"policy head must be one of {HEADS}, got {head!r}")
    if cameras and action == "keypose":
        refuse_cameras()
    if cameras and positions != "world":
        raise ValueError(f"positions={positions!r} applies to state_dict observations; camera "
                         "images are seen from their cameras: use positions='world'")
    if cameras:
        tokenizer = RGBDTokenizer(width, cameras, image_size, patch_size, max_entry_dim,
                                  obs_noise=obs_noise)
        tokenizer.state.register_names(state_entries, encoder)
    else:
        tokenizer = StateDictTokenizer(width, max_entry_dim, obs_noise=obs_noise,
                                       positions=positions, joint_velocities=joint_velocities)
        tokenizer.register_names(state_entries, encoder)
        tokenizer.return_name_tokens = action == "keypose"
    mvte_in = [("language", "tokens"), ("language", "mask"), ("obs_tokens", "tokens"),
               ("obs_tokens", "mask")] + ([prompt_key] if prompt_key is not None else [])
    return TensorDictSequential(
        TensorDictModule(InstructionTable(instructions, encoder, max_tokens),
                         in_keys=["instruction"],
                         out_keys=[("language", "embedding"), ("language", "mask")]),
        TensorDictModule(LanguageProjection(width), in_keys=[("language", "embedding"), ("language", "mask")],
                         out_keys=[("language", "tokens"), ("language", "mask")]),
        TensorDictModule(tokenizer, in_keys=["observation"],
                         out_keys=[("obs_tokens", "tokens"), ("obs_tokens", "mask")]
                         + ([("obs_tokens", "names")] if action == "keypose" else [])),
        TensorDictModule(MultiViewTransformer(width, depth, heads, dropout=dropout), in_keys=mvte_in,
                         out_keys=[("features", "x"), ("features", "mask"), ("features", "prompts")]),
        # the head last: the modules before it draw their initial weights as they always did
        _head_module(action, head, width, horizon, action_dim, diffusion_steps,
                     diffusion_sample_steps, max_entry_dim, keypose_prototypes, keypose_anchors,
                     keypose_min_move, keypose_templates, keypose_held_frames, keypose_toward_frames),
    )


def _head_module(action: str, head: str, width: int, horizon: int, action_dim: int,
                 diffusion_steps: int, diffusion_sample_steps: int, max_entry_dim: int,
                 prototypes: int, anchors: bool | str, min_move: tuple[float, float] | None,
                 templates: str, held_frames: bool = False, toward_frames: bool | str = False) -> TensorDictModule:
    features = [("features", "x"), ("features", "mask")]
    if action == "keypose":
        return TensorDictModule(KeyPoseHead(width, horizon, max_entry_dim, prototypes, anchors=anchors,
                                            min_move=min_move, templates=templates,
                                            held_frames=held_frames, toward_frames=toward_frames),
                                in_keys=features + ["observation", ("obs_tokens", "names")],
                                out_keys=[ACTION_KEY])
    return TensorDictModule(_make_head(head, width, horizon, action_dim, diffusion_steps,
                                       diffusion_sample_steps), in_keys=features, out_keys=[ACTION_KEY])


def _make_head(head: str, width: int, horizon: int, action_dim: int,
               diffusion_steps: int, diffusion_sample_steps: int) -> ChunkHead:
    if head == "diffusion":
        return DiffusionChunkHead(width, horizon, action_dim, train_steps=diffusion_steps,
                                  sample_steps=diffusion_sample_steps)
    return ChunkActionHead(width, horizon, action_dim)


def with_prompts(policy: TensorDictSequential, prompt_modules: Sequence[TensorDictModule],
                 prompt_key="prompts", head: nn.Module | None = None,
                 after: Sequence[TensorDictModule] = ()) -> TensorDictSequential:
    """The same policy (shared parameters) with prompt tokens in the MVTE's prompt slot.

    ``prompt_modules`` write ``prompt_key`` (``[*B, n, C]``) from the batch; ``after`` run
    between the MVTE and the head (e.g. TSP's prompt fusion); ``head`` (a
    ``TensorDictModule``, default: the policy's own) replaces the action head.
    """
    *front, mvte, own_head = list(policy.module)
    mvte = TensorDictModule(mvte.module, in_keys=list(mvte.in_keys) + [prompt_key],
                            out_keys=list(mvte.out_keys))
    return TensorDictSequential(*front, *prompt_modules, mvte, *after,
                                head if head is not None else own_head)


def backbone(policy: TensorDictSequential) -> nn.ModuleList:
    """R: every module of the policy but the action head."""
    return nn.ModuleList(list(policy.module)[:-1])


def policy_weights(policy: TensorDictSequential) -> nn.Module:
    """W: the action head."""
    return policy.module[-1]


WEIGHT_SCOPES = ("head", "head+last_block", "all")


def policy_weight_names(policy: TensorDictSequential, scope: str = "head") -> list[str]:
    """Names (as in ``policy.named_parameters()``) of the policy weights W of ``scope``.

    ``"head"``: the action head (the default, SPEC 3); ``"head+last_block"``: also the MVTE's
    last transformer block and its output norm; ``"all"``: every parameter of the policy
    (the text encoder is never one: it lives outside the policy).
    """
    if scope not in WEIGHT_SCOPES:
        raise ValueError(f"weight scope must be one of {WEIGHT_SCOPES}, got {scope!r}")
    names = [n for n, _ in policy.named_parameters()]
    if scope == "all":
        return names
    head = f"module.{len(policy.module) - 1}."
    chosen = {n for n in names if n.startswith(head)}
    if scope == "head+last_block":
        for i, module in enumerate(policy.module):
            if isinstance(module.module, MultiViewTransformer):
                last = len(module.module.encoder.layers) - 1
                block = (f"module.{i}.module.encoder.layers.{last}.", f"module.{i}.module.norm.")
                chosen |= {n for n in names if n.startswith(block)}
    return [n for n in names if n in chosen]


def split_at_head(policy: TensorDictSequential, head_type: type, user: str
                  ) -> tuple[TensorDictSequential, list, nn.Module]:
    """``(the modules before the head, the head's in_keys, the head)`` of a policy ending in a
    ``head_type`` head (what a loss that calls the head itself needs); ``user`` names the
    caller in the error raised otherwise."""
    *front, head = policy.module
    if not isinstance(head.module, head_type):
        raise ValueError(f"{user} needs a policy ending in a {head_type.__name__}, this one ends in "
                         f"{type(head.module).__name__}")
    return TensorDictSequential(*front), list(head.in_keys), head.module


def action_head(policy: nn.Module) -> ChunkHead:
    """The first action head (:class:`ChunkHead`) in ``policy`` (every head of a policy
    shares its action normalisation: later heads are copies of the base one)."""
    for module in policy.modules():
        if isinstance(module, ChunkHead):
            return module
    raise ValueError("this policy has no action head (ChunkHead)")


def weights_of(module: nn.Module, names: Iterable[str] | None = None) -> TensorDict:
    """A detached copy of ``module``'s parameters (not its buffers) as a TensorDict, nested
    like the module; ``names`` (from :func:`policy_weight_names`) keeps only those."""
    params = dict(module.named_parameters())
    if names is not None:
        params = {n: params[n] for n in names}
    return TensorDict({k: p.detach().clone() for k, p in params.items()}, []).unflatten_keys(".")


def template_state(policy: TensorDictSequential) -> TensorDict:
    """A detached copy of the key-pose head's templates (``KEYPOSE_TEMPLATE_PARAMS``) and of
    which of them are seeded (``template_used``), keyed as in ``policy``: what a task acts with
    besides its weights where later sessions seed more templates (empty for other heads)."""
    prefix = f"module.{len(policy.module) - 1}.module."
    named = {**dict(policy.named_parameters()), **dict(policy.named_buffers())}
    keep = {prefix + n for n in (*KEYPOSE_TEMPLATE_PARAMS, "template_used", "proto_closed", "template_axes")}
    return TensorDict({n: v.detach().clone() for n, v in named.items() if n in keep}, []).unflatten_keys(".")


@torch.no_grad()
def assign_weights(module: nn.Module, weights: TensorDictBase) -> None:
    """Copy ``weights`` (from :func:`weights_of` of ``module``, any subset) into ``module``'s
    parameters in place; the others are left as they are."""
    params = dict(module.named_parameters())
    for name, value in weights.flatten_keys(".").items():
        if name not in params or params[name].shape != value.shape:
            raise ValueError(f"weights do not fit {type(module).__name__}: parameter {name!r} "
                             + ("does not exist" if name not in params else
                                f"is {tuple(params[name].shape)}, the weights {tuple(value.shape)}"))
        params[name].copy_(value)


class PerTaskWeights(TensorDictModuleBase):
    """``policy`` run with the weights W of each sample's task (one forward per task).

    Args:
        policy: the policy to run (e.g. a TSP policy from
            :func:`~topic_rl.modules.tsp.add_task_prompts`).
        root: the module ``weights`` are rooted at (from :func:`weights_of`); it shares its
            parameters with ``policy``.
        weights: one TensorDict per task index (a subset of ``root``'s parameters), or a
            single one every task uses.
        task_module: writes ``task_key`` from the batch (e.g. TSP's instruction lookup);
            needed with per-task weights.

    The weights are swapped in for the call only (``TensorDict.to_module``): ``root`` keeps
    its own parameters.
    """

    def __init__(self, policy: TensorDictSequential, root: nn.Module,
                 weights: Sequence[TensorDictBase] | TensorDictBase,
                 task_module: TensorDictModuleBase | None = None, task_key="task_index",
                 action_key=ACTION_KEY):
        super().__init__()
        self.policy, self.root, self.task_module = policy, root, task_module
        self.shared = isinstance(weights, TensorDictBase)
        if not self.shared and task_module is None:
            raise ValueError("per-task weights need a task_module that writes the task index")
        self.weights = weights if self.shared else list(weights)
        self.task_key, self.action_key = task_key, action_key
        self.in_keys = list(policy.in_keys)
        self.out_keys = [action_key, task_key]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.shared:
            with self.weights.to_module(self.root):
                out = self.policy(td.clone(False))
            return td.update(out.select(*self.out_keys))
        task = self.task_module(td.clone(False)).get(self.task_key)
        tasks = task.unique().tolist()
        if len(tasks) == 1:  # the usual case: an evaluation batch is one task's envs
            with self.weights[tasks[0]].to_module(self.root):
                out = self.policy(td.clone(False))
            td.set(self.action_key, out.get(self.action_key))
            td.set(self.task_key, task)  # also where the policy itself does not write it
            return td
        action = None
        for t in tasks:
            sel = task == t
            with self.weights[t].to_module(self.root):
                chunk = self.policy(td[sel].clone(False)).get(self.action_key)
            if action is None:
                action = chunk.new_zeros(*task.shape, *chunk.shape[task.dim():])
            action[sel] = chunk
        td.set(self.task_key, task)
        td.set(self.action_key, action)
        return td


def load_weights(module: nn.Module, weights: TensorDict) -> None:
    """Copy ``weights`` (from :func:`weights_of` of a like module: every parameter) into
    ``module`` in place; :func:`assign_weights` takes a subset."""
    missing = sorted({n for n, _ in module.named_parameters()} - set(weights.flatten_keys(".").keys()))
    if missing:
        raise ValueError(f"weights do not fit {type(module).__name__}: missing {missing}")
    assign_weights(module, weights)


def instructions_of(policy: TensorDictSequential) -> tuple[str, ...]:
    """The instruction table the policy's ``instruction`` entry indexes."""
    for module in policy.module:
        if isinstance(module.module, InstructionTable):
            return module.module.instructions
    raise ValueError("this policy has no InstructionTable")


def policy_encoder(policy: TensorDictSequential) -> MultiViewTransformer:
    """The policy's MVTE (its token width, or the parameters a LoRA adapter wraps)."""
    for module in policy.module:
        if isinstance(module.module, MultiViewTransformer):
            return module.module
    raise ValueError("this policy has no MultiViewTransformer")


def policy_width(policy: TensorDictSequential) -> int:
    """Token width C of the policy's MVTE."""
    return policy_encoder(policy).segment.shape[-1]


def state_tokenizer(policy: TensorDictSequential) -> StateDictTokenizer:
    """The policy's state-dict tokenizer (to register new entry names or fit normalisation)."""
    for module in policy.module:
        if isinstance(module.module, StateDictTokenizer):
            return module.module
        if isinstance(module.module, RGBDTokenizer):
            return module.module.state
    raise ValueError("this policy has no StateDictTokenizer")
