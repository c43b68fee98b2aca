"""Run one strategy through an FSAIL stream: train, evaluate every seen task, checkpoint.

:func:`run_fsail` goes session by session: ``begin_session`` -> ``fit`` -> ``end_session``
-> evaluation on every task seen so far (one row of the accuracy matrix ``acc[r, t, i]``,
per evaluation repeat ``r``) -> an atomic checkpoint (strategy state, the accuracy matrix,
the stream's memory indices, torch's RNG state, wall times). A killed run started again
with the same arguments resumes at the first unfinished session; since every session's
batches and seeds are fixed by ``(seed, session)`` it ends with the same matrix.

The base session can be shared (``base_dir``): the first run trains it and stores the
strategy's ``base_state()`` (the policy's weights, by default) and its evaluation there;
every later run with the same base folder (same suite, seed, policy and base training
settings, and the strategy's ``base_signature()``, which the caller encodes in the folder
name) loads them instead of training again. Methods whose session-0 policy is not the plain
base policy set ``shares_base_eval = False`` and are evaluated themselves.

Example:
    >>> from topic_rl.fsail.runner import run_fsail  # doctest: +SKIP
    >>> result = run_fsail(strategy, stream, evaluator, out_dir="outputs/finetune")  # doctest: +SKIP
    >>> result["metrics"]["average_acc"]  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path

import torch

from topic_rl.fsail.metrics import metrics_over_repeats
from topic_rl.fsail.stream import FSAILStream
from topic_rl.io import atomic_save, atomic_write_text, exclusive
from topic_rl.modules.keypose_head import set_session_frames

CHECKPOINT = "checkpoint.pt"
log = logging.getLogger(__name__)


class RunCheckpointError(RuntimeError):
    """A run checkpoint or shared-base file this run cannot use: another configuration's, or unreadable."""


def _eval_fingerprint(evaluator) -> dict:
    # settings that change what is measured; progress bars and video recording do not. The
    # suite counts by name and content, not by path: another clone or a moved checkout matches
    cfg = {k: v for k, v in asdict(evaluator.cfg).items()
           if k not in ("progress", "video_dir", "video_episodes")}
    text = Path(evaluator.suite.path).read_bytes()
    return {"eval": cfg, "suite": evaluator.suite.name, "suite_sha256": hashlib.sha256(text).hexdigest()[:16]}


def _read(path: Path, what: str):
    """``path`` (a torch file, or JSON for ``.json``), or a :class:`RunCheckpointError` naming it.

    Files are written atomically, so an unreadable one was damaged or put there from outside.
    """
    try:
        if path.suffix == ".json":
            return json.loads(path.read_text())
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated zip, foreign pickle, bad JSON: all the same to a user
        raise RunCheckpointError(f"{path}: unreadable {what} ({type(err).__name__}: {err}); delete it "
                                 f"to start this part over") from err


def fingerprints_match(stored: dict, current: dict, suite_path: str | Path) -> bool:
    """``stored == current``; a fingerprint written before suites counted by content (its
    ``suite`` the file's path, no hash) matches when the file name and everything else agree."""
    if stored == current:
        return True
    if not isinstance(stored, dict) or "suite_sha256" in stored or "suite_sha256" not in current:
        return False
    legacy = {k: v for k, v in current.items() if k != "suite_sha256"}
    legacy["suite"] = stored.get("suite")
    return stored == legacy and Path(str(stored.get("suite"))).name == Path(suite_path).name


def run_fsail(strategy, stream: FSAILStream, evaluator, *, out_dir: str | Path, logger=None,
              base_dir: str | Path | None = None, stop_after: int | None = None,
              run_info: dict | None = None, shot_seed_episodes: int = 0,
              base_threads: int | None = None) -> dict:
    """Run (or resume) ``strategy`` on ``stream``; returns the run's result dict.

    ``base_threads``: torch threads while session 0 trains (``0``: every core this process may
    use; ``None``: as set). The base session is a grid's serial part: the jobs sharing it wait
    for it, so their cores are free while one job trains it.

    ``shot_seed_episodes`` > 0 also rolls the policy out after each incremental session from
    the initial states of (up to that many of) each new task's own training shots: success
    there but not on the evaluation seeds means the policy fits its demos and does not
    generalise; failure there means it did not even fit them. Stored per session as
    ``shot_seed_success`` (not part of the accuracy matrix).

    ``stop_after`` ends the run after that session (as if killed there; used by tests and
    to split long runs). ``run_info["config"]`` is stored with the result;
    ``run_info["identity"]`` (default: all of ``run_info``) must match a checkpoint's to
    resume from it.
    """
    if base_threads is not None and base_threads < 0:
        raise ValueError(f"base_threads must be >= 0 (0: every core) or None, got {base_threads}")
    out_dir = Path(out_dir)
    tasks = stream.task_order()
    intro = [next(s for s in range(stream.num_sessions) if t in stream.tasks_seen(s)) for t in tasks]
    columns = {t.name: i for i, t in enumerate(tasks)}
    repeats = evaluator.cfg.repeats or max(t.eval_repeats for t in tasks)
    run_info = dict(run_info or {})
    fingerprint = {"run": run_info.get("identity", run_info), "strategy": strategy.describe(), **_eval_fingerprint(evaluator),
                   "shots": stream.shots, "seed": stream.seed}
    acc = torch.full((repeats, stream.num_sessions, len(tasks)), float("nan"))
    times: list[dict] = []
    shot_seed: dict[str, dict[str, float]] = {}  # session -> {new task: success from its shots' seeds}
    lookup: dict[str, dict] = {}  # session -> {task: which task the method took its episodes for}
    start = 0
    ckpt_path = out_dir / CHECKPOINT
    if ckpt_path.is_file():
        state = _read(ckpt_path, "run checkpoint")
        if not isinstance(state, dict) or not fingerprints_match(state.get("fingerprint"), fingerprint,
                                                                 stream.suite.path):
            raise RunCheckpointError(
                f"{ckpt_path}: written by another run configuration; use another output folder "
                "or delete this one to start over")
        strategy.load_state_dict(state["strategy"])
        acc, times, start = state["acc"], state["times"], state["completed"] + 1
        shot_seed = dict(state.get("shot_seed", {}))
        lookup = dict(state.get("lookup", {}))
        torch.set_rng_state(state["rng"])
    last = stream.num_sessions - 1 if stop_after is None else min(stop_after, stream.num_sessions - 1)

    for t in range(start, last + 1):
        torch.manual_seed(stream.seed * 1000 + t)  # each session's randomness fixed by (seed, t)
        session = stream.session(t)
        if start and t == start and stream.memory is not None:
            _check_memory(stream, state, ckpt_path, start)
        tic = time.time()
        set_session_frames(strategy.policy, incremental=t > 0)  # before the session seeds templates
        strategy.begin_session(session)
        base = Path(base_dir) if base_dir is not None and t == 0 else None
        # jobs started together train a shared base once: the others wait, then load it
        with exclusive(base / "base.lock", f"the shared base session {base}") if base is not None \
                else contextlib.nullcontext():
            if base is not None and (base / "policy.pt").is_file():
                strategy.load_base_state(_read(base / "policy.pt", "shared base session"))
                train_stats = {"shared_base": str(base)}
            else:
                ckpt = (base / "train.pt") if base is not None else out_dir / f"session{t}_train.pt"
                with torch_threads(base_threads if t == 0 else None):
                    train_stats = strategy.fit(session, checkpoint=ckpt)
                if base is not None:
                    atomic_save(strategy.base_state(), base / "policy.pt")
                ckpt.unlink(missing_ok=True)
        # what end_session draws must not depend on whether fit trained or loaded the base
        torch.manual_seed(stream.seed * 1000 + t + 500_000)
        stream.reseed(session, salt=29)
        strategy.end_session(session)
        train_s = time.time() - tic

        tic = time.time()
        row, picks = _evaluate_session(strategy, evaluator, session, base)
        if picks:
            lookup[str(t)] = picks
        for name, rates in row.items():
            acc[:, t, columns[name]] = rates[:repeats]
        if shot_seed_episodes and t > 0:
            shot_seed[str(t)] = _shot_seed_success(strategy, evaluator, session, shot_seed_episodes)
        eval_s = time.time() - tic
        times.append({"session": t, "train_s": train_s, "eval_s": eval_s, **{
            k: v for k, v in train_stats.items() if isinstance(v, (int, float, str))}})
        # one line per session (under Hydra: the console and the job's log file)
        log.info("%s: session %d of %d done (train %.0f s, eval %.0f s): %s", _shown(out_dir), t,
                 stream.num_sessions - 1, train_s, eval_s,
                 ", ".join(f"{name} {float(acc[:, t, columns[name]].mean()):.2f}" for name in row))
        if logger is not None:
            logger.log_scalar("fsail/session_acc", float(torch.nanmean(acc[:, t]).item()), step=t)
            for name in row:
                logger.log_scalar(f"fsail/acc/{name}", float(acc[:, t, columns[name]].mean()), step=t)
        atomic_save({"completed": t, "acc": acc, "strategy": strategy.state_dict(),
                     "stream": stream.state_dict(), "rng": torch.get_rng_state(), "times": times,
                     "fingerprint": fingerprint, "shot_seed": shot_seed, "lookup": lookup}, ckpt_path)
        result = make_result(acc[:, : t + 1], tasks, intro, stream, strategy, run_info, times,
                             complete=t == stream.num_sessions - 1, shot_seed=shot_seed, lookup=lookup)
        atomic_write_text(out_dir / "results.json", json.dumps(result, indent=1))
    if start > last:  # nothing left to run: the stored result
        result = make_result(acc[:, : last + 1], tasks, intro, stream, strategy, run_info, times,
                             complete=last == stream.num_sessions - 1, shot_seed=shot_seed, lookup=lookup)
    return result


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's intra-op threads set to ``n`` inside (``0``: every core this process may use;
    ``None``: unchanged), restored after."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n or len(os.sched_getaffinity(0)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _shown(path) -> str:
    """``path`` as a log line names it: relative to the working directory where it lies below it."""
    path = Path(path).absolute()
    try:
        return path.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return path.as_posix()


def _check_memory(stream, state, path, start: int) -> None:
    """The memory rebuilt on resume must hold what the run had kept when it checkpointed.

    The checkpoint of session ``start - 1`` was written while that session was open, so its
    memory held the sessions before it; opening ``start`` has since added that session's own
    share, which the comparison leaves out.
    """
    saved = state["stream"]["memory"]["kept"]
    rebuilt = {name: kept for name, kept in stream.memory.kept.items() if kept["session"] < start - 1}
    if saved != rebuilt:
        raise RunCheckpointError(f"{path}: the replay memory rebuilt on resume differs from the "
                                 "one the run kept (demo cache changed?); start the run over")


def _shot_seed_success(strategy, evaluator, session, episodes: int) -> dict[str, float]:
    policy = strategy.eval_policy()
    out = {}
    for task in session.new_tasks:
        seeds = session.partition.task_buffer(task.name).episode_seeds()[:episodes]
        out[task.name] = evaluator.run_episodes(policy, task, seeds).float().mean().item()
    return out


def _evaluate_session(strategy, evaluator, session, base: Path | None) -> tuple[dict, dict]:
    """``{task: success per repeat}`` on every seen task (session 0 shared through ``base``),
    and, for a method that finds the task itself, what it took each task's episodes for."""
    cache = base / "eval.json" if base is not None and getattr(strategy, "shares_base_eval", True) else None
    if cache is None:
        return _evaluate_seen(strategy, evaluator, session, None)
    with exclusive(base / "eval.lock", f"the shared base evaluation {cache}"):  # evaluated once
        return _evaluate_seen(strategy, evaluator, session, cache)


def _evaluate_seen(strategy, evaluator, session, cache: Path | None) -> tuple[dict, dict]:
    fingerprint = _eval_fingerprint(evaluator)
    if cache is not None and cache.is_file():
        stored = _read(cache, "shared base evaluation")
        if fingerprints_match(stored["fingerprint"], fingerprint, evaluator.suite.path):
            return {k: torch.tensor(v) for k, v in stored["success"].items()}, {}
    result = evaluator.evaluate(strategy.eval_policy(), session.seen_tasks, identify=strategy.identify)
    row = {k: v.float() for k, v in result.items()}
    if cache is not None:
        atomic_write_text(cache, json.dumps({"fingerprint": fingerprint,
                                             "success": {k: v.tolist() for k, v in row.items()}}))
    return row, dict(getattr(evaluator, "lookup", {}))


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("topic-rl", "torch", "torchrl", "tensordict", "mani-skill", "sapien", "gymnasium"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _json_safe(value):
    """NaN (e.g. forgetting before any later session) -> null, so the file is strict JSON."""
    if isinstance(value, float):
        return None if value != value else value
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def make_result(acc: torch.Tensor, tasks, intro, stream, strategy, run_info: dict, times: list,
                complete: bool, shot_seed: dict | None = None, lookup: dict | None = None) -> dict:
    """The ``results.json`` content of a (possibly partial) run."""
    episodes = [e for per_task in (lookup or {}).values() for v in per_task.values() for e in v["episodes"]]
    found = {str(t): {name: v["accuracy"] for name, v in per_task.items()} for t, per_task in (lookup or {}).items()}
    sessions = acc.shape[1]
    mean, std = acc.mean(0), acc.std(0, unbiased=False)
    to_list = lambda m: [[None if torch.isnan(v) else round(float(v), 6) for v in row] for row in m]  # noqa: E731
    memory = stream.memory.num_episodes() if stream.memory is not None else {}
    return _json_safe({
        "suite": stream.suite.name,
        "shots": stream.shots,
        "method": strategy.name,
        "reference": strategy.reference,
        "seed": stream.seed,
        "complete": complete,
        "tasks": [t.name for t in tasks],
        "task_session": list(intro),
        "acc_matrix": to_list(mean),
        "acc_std": to_list(std),
        "acc_per_repeat": [to_list(a) for a in acc],
        "metrics": metrics_over_repeats(acc, intro) if sessions else {},
        "strategy": strategy.describe(),
        "extras": strategy.extras(),
        "shot_seed_success": shot_seed or None,
        # the task each episode was taken for (TSP/TOPIC find it from the instruction)
        "lookup_accuracy": None if not episodes else round(
            sum(e[2] == name for per_task in lookup.values() for name, v in per_task.items()
                for e in v["episodes"]) / len(episodes), 6),
        "lookup_per_session": found or None,
        "lookup": lookup or None,
        "replay_memory": {"per_task": stream.memory.per_task, "episodes": memory} if memory else None,
        "config": run_info.get("config"),
        "versions": package_versions(),
        "wall_times": times,
        "wall_time_s": sum(t["train_s"] + t["eval_s"] for t in times),
    })
