"""make_* factories shared by the recipes (suite, buffers, policy, logger)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


BASE_FINGERPRINT = "fingerprint.json"  # a grid's shared base: the settings of its policy.pt


def make_suite(name: str):
    """``envs/<name>.yaml`` or a path."""
    from topic_rl.envs import load_suite

    path = Path(name)
    if not path.suffix:
        path = REPO / "envs" / f"{name}.yaml"
    return load_suite(path)


def recipe_config(name: str = "fsail", overrides=()):
    """The recipe config ``recipes/config/<name>.yaml`` as Hydra composes it (its defaults
    list included) with ``overrides`` (Hydra's ``key=value`` syntax): what a tool that runs
    "the recipes' policy" outside a recipe builds from, so it cannot drift from them. An
    override of a removed policy option is refused by name (or, set to the value kept, dropped)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        return compose(name, overrides=_without_removed_overrides(overrides))


def _without_removed_overrides(overrides) -> list:
    """``key=value`` overrides with each removed policy option checked by name and dropped."""
    kept = []
    for item in overrides:
        key, _, value = str(item).lstrip("+").partition("=")
        option = key.removeprefix("policy.")
        if key.startswith("policy.") and option in REMOVED_POLICY_OPTIONS:
            check_removed_options({option: value})
            continue
        kept.append(item)
    return kept


def read_policy_file(path, flag: str) -> dict:
    """``{"policy": state dict, "fingerprint": settings or None}`` of a saved policy: a grid's
    shared base ``policy.pt`` (a bare state dict, its settings in the ``BASE_FINGERPRINT``
    file beside it), or ``recipes/base.py``'s training checkpoint and
    ``tools/bench_keypose_shots.py --save-policy``'s file (both with the settings they were
    trained under). ``flag`` names the option the path came from in the error."""
    import json
    import sys

    path = Path(path)
    if not path.is_file():
        sys.exit(f"{flag} {path}: no such file; pass a base session's policy.pt or a --save-policy file")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if isinstance(state, dict) and "policy" in state and "fingerprint" in state:
        return {"policy": state["policy"], "fingerprint": state["fingerprint"]}
    beside = path.parent / BASE_FINGERPRINT
    if beside.is_file():
        return {"policy": state, "fingerprint": json.loads(beside.read_text())}
    # options such as toward frames add no parameters: nothing in the weights says they were on
    print(f"{flag} {path}: no settings saved with it (no {BASE_FINGERPRINT} beside it: a grid's base "
          "from before 2026-12-23); it is read with the recipes' policy defaults, so pass every "
          "policy option it was trained with as an override", file=sys.stderr)
    return {"policy": state, "fingerprint": None}


def write_base_fingerprint(base_dir: Path, cfg, suite) -> None:
    """The settings a grid's shared base session is trained under, beside its ``policy.pt``
    (which is a bare state dict), so that tools reading that file read it as it was trained
    (:func:`read_policy_file`). The folder's name hashes the same settings: written once."""
    import json

    from topic_rl.io import atomic_write_text

    path = Path(base_dir) / BASE_FINGERPRINT
    if not path.is_file():
        atomic_write_text(path, json.dumps(base_fingerprint(cfg, suite), indent=1, sort_keys=True))


def saved_policy_config(saved: dict | None, overrides=()):
    """The FSAIL recipe's config with a saved policy's own settings (its ``fingerprint``, where
    it has one) over its ``policy``, and ``overrides`` (``key=value``) over both."""
    from omegaconf import OmegaConf

    cfg = recipe_config("fsail")
    if saved is not None and saved.get("fingerprint"):
        cfg.policy = OmegaConf.merge(cfg.policy, without_removed_options(saved["fingerprint"]["policy"]))
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(_without_removed_overrides(overrides)))


def make_cfg_policy(cfg, suite, encoder, state_entries=()):
    """The plain policy of ``cfg.policy`` (state entries may be registered later, per session)."""
    from topic_rl.modules.policy import make_policy

    if not suite.action_dim:
        raise ValueError(f"{suite.path}: the recipes need the suite's shared `action_dim`")
    check_removed_options(cfg.policy)
    action = cfg.policy.get("action", "dense")
    if action == "dense" and cfg.policy.get("head", "mlp") == "diffusion" and not bc_config(cfg.train).action_norm:
        warnings.warn("policy.head=diffusion with train.action_norm=false: the diffusion head then "
                      "works in raw action units, which its noise schedule and sample clip (in units "
                      "of unit-std actions) are not made for; set train.action_norm=true", stacklevel=2)
    torch.manual_seed(cfg.seed)
    return make_policy(suite.instructions, encoder, state_entries, action_dim=suite.action_dim,
                       horizon=make_targets(cfg).horizon, width=cfg.policy.width, depth=cfg.policy.depth,
                       heads=cfg.policy.heads, max_tokens=cfg.policy.max_tokens,
                       max_entry_dim=cfg.policy.max_entry_dim, obs_noise=cfg.policy.get("obs_noise", 0.0),
                       head=cfg.policy.get("head", "mlp"),
                       diffusion_steps=cfg.policy.get("diffusion_steps", 100),
                       diffusion_sample_steps=cfg.policy.get("diffusion_sample_steps", 10),
                       dropout=cfg.policy.get("dropout", 0.0),
                       positions=cfg.policy.get("positions", "world"),
                       # a run's config from before the option (no key) read them
                       joint_velocities=_joint_velocities(cfg.policy.get("joint_velocities", True), action),
                       action=action, keypose_prototypes=cfg.policy.get("keypose_prototypes", 64),
                       # a saved run's config from before these options (no key) ran what
                       # these fallbacks say, not today's defaults
                       keypose_anchors=cfg.policy.get("keypose_anchors", True),
                       keypose_templates=cfg.policy.get("keypose_templates", "all"),
                       keypose_held_frames=cfg.policy.get("keypose_held_frames", True),
                       keypose_toward_frames=cfg.policy.get("keypose_toward_frames", False),
                       keypose_min_move=_min_move(cfg.policy.get("keypose_min_move")))


# policy options removed after they measured no gain: (the value kept, the note with the figures)
REMOVED_POLICY_OPTIONS = {
    "state_value_mixing": (None, "2026-12-17", "docs/experiments/2026-12-16-dense-chunks.md"),
    "head_pool": ("mean", "2026-12-21", "docs/experiments/2026-12-16-dense-chunks.md"),
    "keypose_offsets": ("choose", "2026-12-21", "docs/experiments/2026-12-17-keypose-templates.md"),
    "keypose_samples": ("arrivals", "2026-12-21", "docs/experiments/2026-12-18-superseded.md"),
}


def check_removed_options(policy_cfg) -> None:
    """Refuse a removed policy option set to anything but the behaviour that was kept (a saved
    run's config may still hold the kept value), naming the option and where its figures are."""
    for name, (kept, date, note) in REMOVED_POLICY_OPTIONS.items():
        if name in policy_cfg and (kept is None or policy_cfg[name] != kept):
            what = "" if kept is None else f" (only {kept!r} is left, always on)"
            raise ValueError(f"policy.{name}={policy_cfg[name]!r}: the option was removed on {date}{what} after it "
                             f"measured no gain ({note}); drop it from the command")


def without_removed_options(policy_cfg) -> dict:
    """A saved run's ``policy`` settings without the removed options (each checked first: a
    policy trained with a removed behaviour is refused by name)."""
    from omegaconf import OmegaConf

    check_removed_options(policy_cfg)
    plain = OmegaConf.to_container(policy_cfg) if OmegaConf.is_config(policy_cfg) else dict(policy_cfg)
    return {k: v for k, v in plain.items() if k not in REMOVED_POLICY_OPTIONS}


def _joint_velocities(value, action: str) -> bool:
    """``policy.joint_velocities``: null reads them for dense actions (the controller's state)
    and not for key poses (queried where the executor has settled the arm: BENCHMARKS.md)."""
    if value is None:
        return action != "keypose"
    if not isinstance(value, bool):
        raise ValueError(f"policy.joint_velocities must be true, false or null, got {value!r}")
    return value


def _min_move(value):
    """``policy.keypose_min_move``: ``[metres, radians]`` or null."""
    if value is None:
        return None
    if len(value) != 2:
        raise ValueError(f"policy.keypose_min_move must be [metres, radians] or null, got {list(value)}")
    return float(value[0]), float(value[1])


def make_targets(cfg):
    """What the buffers pair each transition with: the next ``policy.keyposes`` key poses
    (``policy.action=keypose``) or the next ``policy.horizon`` actions (``dense``)."""
    from topic_rl.data.buffers import ActionTargets

    if cfg.policy.get("action", "dense") == "keypose":
        return ActionTargets("keypose", cfg.policy.get("keyposes", 1))
    return ActionTargets("dense", cfg.policy.horizon)


def make_eval_config(cfg):
    """The evaluator's settings of ``cfg.eval``. Key poses are executed one at a time and the
    policy queried again at each arrival: no chunk stride, no temporal ensembling."""
    from omegaconf import OmegaConf

    from topic_rl.fsail.evaluator import EvalConfig

    settings = OmegaConf.to_container(cfg.eval, resolve=True)
    if cfg.policy.get("action", "dense") == "keypose":
        settings.update(action="keypose", steps_per_chunk=1, temporal_ensemble=False)
    return EvalConfig(**settings)


def make_base_policy(cfg, suite, partition, encoder):
    """The plain policy, its observation (and, with ``train.action_norm``, action)
    normalisation fitted on ``partition``."""
    from topic_rl.continual.trainer import fit_normalization

    policy = make_cfg_policy(cfg, suite, encoder)
    fit_normalization(policy, partition, encoder, actions=bc_config(cfg.train).action_norm)
    return policy


def base_session_policy(policy_cfg):
    """``policy_cfg`` as the base session trains it, for the shared base's folder name: toward
    frames in the incremental sessions only (``keypose_toward_frames=sessions``) train the
    base session as without them, so such runs share that base.

    Example:
        >>> from omegaconf import OmegaConf
        >>> base_session_policy(OmegaConf.create({"keypose_toward_frames": "sessions"}))
        {'keypose_toward_frames': False}
    """
    from omegaconf import OmegaConf

    if policy_cfg.get("keypose_toward_frames") == "sessions":
        return OmegaConf.merge(policy_cfg, {"keypose_toward_frames": False})
    return policy_cfg


def base_fingerprint(cfg, suite) -> dict:
    """What a base-recipe checkpoint must have been written under to be resumed or read
    (beside the BC settings, which the trainer checks itself)."""
    from omegaconf import OmegaConf

    out = {"suite": suite.name, "seed": cfg.seed, "policy": OmegaConf.to_container(cfg.policy, resolve=True)}
    if cfg.get("wordings", "instruction") != "instruction":  # absent by default: older runs resume
        out["wordings"] = cfg.wordings
    return out


def load_base_run(run: Path):
    """A finished or interrupted ``recipes/base.py`` run folder, read back for analysis:
    ``(cfg, suite, base partition, policy, trainer)``, the policy holding the checkpoint's
    weights (the trainer refuses a checkpoint written under other settings)."""
    import sys

    from omegaconf import OmegaConf

    from topic_rl.continual.trainer import BCTrainer
    from topic_rl.data.buffers import build_session_buffers
    from topic_rl.modules.text import FrozenTextEncoder

    config, ckpt = Path(run) / ".hydra" / "config.yaml", Path(run) / "policy.pt"
    for path in (config, ckpt):
        if not path.is_file():
            sys.exit(f"{path}: missing; pass the folder of a recipes/base.py run")
    cfg = OmegaConf.load(config)
    # Hydra rewrites .hydra/config.yaml on every call, also one the trainer then refused: the
    # checkpoint itself says what its weights were trained under
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001  (the trainer below names what is wrong with the file)
        state = None
    if isinstance(state, dict) and state.get("fingerprint"):
        cfg.seed, cfg.policy = state["fingerprint"]["seed"], state["fingerprint"]["policy"]
        cfg.wordings = state["fingerprint"].get("wordings", "instruction")
        cfg.train = {**OmegaConf.to_container(cfg.train), **state["config"]}
    suite = make_suite(cfg.suite)
    base = build_session_buffers(suite, shots=max(suite.shots), horizon=make_targets(cfg), seed=cfg.seed,
                                 wordings=cfg.get("wordings", "instruction")).partition(0)
    policy = make_base_policy(cfg, suite, base, FrozenTextEncoder())
    trainer = BCTrainer(policy, bc_config(cfg.train), checkpoint=ckpt,
                        fingerprint=base_fingerprint(cfg, suite))
    return cfg, suite, base, policy, trainer


def bc_config(section):
    """A :class:`~topic_rl.continual.trainer.BCConfig` from a config section."""
    from dataclasses import fields

    from topic_rl.continual.trainer import BCConfig

    return BCConfig(**{f.name: section[f.name] for f in fields(BCConfig) if f.name in section})


def config_hash(*parts) -> str:
    """Short stable hash of config sections (names the shared base-session folder)."""
    import hashlib
    import json

    from omegaconf import OmegaConf

    blob = json.dumps([OmegaConf.to_container(p, resolve=True) if OmegaConf.is_config(p) else p
                       for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def make_logger(cfg, out_dir: Path, name: str):
    """TorchRL logger: wandb offline unless a key is set (no network needed), or csv."""
    if not cfg.logger.backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if cfg.logger.backend == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")
        kwargs["wandb_kwargs"] = {"offline": not os.environ.get("WANDB_API_KEY"),
                                  "project": cfg.logger.project}
    return get_logger(cfg.logger.backend, str(out_dir), name, **kwargs)
