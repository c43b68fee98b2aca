"""Expert demonstrations for a suite: ManiSkill motion planners -> replay -> TensorDicts.

For every task of a suite, in parallel over tasks (one process per core):

1. run the task's motion-planning solution (ManiSkill's, or ours from
   :mod:`topic_rl.envs.solutions`) on the task's demo seeds in order, recording only successful
   plans (``pd_joint_pos`` actions and env states, as ManiSkill's planner tool does);
2. convert them with ManiSkill's ``replay_trajectory`` to the suite's observation mode and
   controller, keeping only the replays that still succeed (with two corrections to the
   replay tool, :mod:`topic_rl.data.maniskill_fixes`);
3. store the first ``num_demos`` converted demos as one memory-mapped TensorDict per task in
   the cache (:mod:`topic_rl.data.store`), keyed by :func:`demo_key`.

Work proceeds in chunks of consecutive seeds; each finished chunk is stored atomically, so a
killed run resumes at the first unfinished chunk and produces the same demos.

Example:
    $ python tools/make_demos.py --suite envs/mini.yaml
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from topic_rl.data.store import (
    DemoCacheError,
    cache_root,
    load_demos,
    read_manifest,
    save_demos,
)
from topic_rl.data.version import DEMO_FORMAT_VERSION

CHUNK_SEEDS = 20
# chunks that planned demos yet converted none, after which generation stops for a task
DEAD_CONVERSION_CHUNKS = 3


class DemoGenerationError(RuntimeError):
    """The planner could not produce the demos a task asks for."""


@dataclass
class TaskReport:
    """What generation did for one task."""

    task: str
    key: str
    seeds_tried: int = 0
    planner_successes: int = 0
    converted: int = 0
    kept: int = 0
    transitions: int = 0
    seconds: float = 0.0
    cached: bool = False

    @property
    def planner_success_rate(self) -> float:
        return self.planner_successes / max(self.seeds_tried, 1)

    @property
    def conversion_yield(self) -> float:
        return self.converted / max(self.planner_successes, 1)


def _solution_modules(path: Path, package: Path) -> list[Path]:
    """``path`` and, when it lies in our solutions ``package``, the package's modules it
    imports, transitively (``topic_rl.envs.solutions.<name>`` in its source), sorted."""
    if path.parent != package:
        return [path]
    found, todo = set(), [path]
    while todo:
        module = todo.pop()
        if module in found:
            continue
        found.add(module)
        for name in re.findall(r"topic_rl\.envs\.solutions\.(\w+)", module.read_text()):
            if (package / f"{name}.py").is_file():
                todo.append(package / f"{name}.py")
    return sorted(found)


def _source_files(task) -> list[Path]:
    """Files of code whose behaviour the task's demos depend on (beyond ManiSkill's version)."""
    import importlib.util
    import inspect

    import gymnasium as gym

    import topic_rl.data.maniskill_fixes as fixes
    import topic_rl.envs.solutions as ours

    files = [Path(fixes.__file__)]
    solve = solutions().get(task.env_id)
    if solve is not None:
        path = Path(inspect.getsourcefile(solve))
        # one of ours: its module and the package's modules it imports (planning helpers, another
        # solution's constants), so that editing one solution regenerates only what uses it
        files += _solution_modules(path, Path(ours.__file__).parent)
    spec = gym.registry.get(task.env_id)
    entry = getattr(spec, "entry_point", None)
    if isinstance(entry, str) and entry.startswith("topic_rl."):
        found = importlib.util.find_spec(entry.split(":")[0])
        if found is not None and found.origin:
            files.append(Path(found.origin))  # a task of ours: its env code
    return files


def demo_key(task) -> str:
    """Cache key of a task's demos: changes whenever anything they depend on changes.

    That is the task's env, robot, obs mode, controller, episode limit, demo count and seeds,
    the ManiSkill version, the demo format version, and the source of the code that makes the
    demos: the planner solution (for ours, every solution module), our own task's env, and
    the replay-tool corrections.
    """
    import importlib.metadata as md

    import topic_rl.envs.tasks  # noqa: F401  (registers our tasks, whose source is hashed)

    code = hashlib.sha256()
    for path in _source_files(task):
        code.update(path.name.encode() + path.read_bytes())
    payload = {
        "env_id": task.env_id,
        "robot_uids": task.robot_uids,
        "obs_mode": task.obs_mode,
        "control_mode": task.control_mode,
        "num_demos": task.num_demos,
        "demo_seed": task.demo_seed,
        "demo_seed_budget": task.demo_seed_budget,
        "max_episode_steps": task.max_episode_steps,
        "mani_skill": md.version("mani-skill"),
        "format": DEMO_FORMAT_VERSION,
        "code": code.hexdigest(),
    }
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]
    return f"{task.name}-{digest}"


def demo_entry(task, root: Path | None = None) -> Path:
    """Cache folder of a task's demos."""
    return (root or cache_root()) / "demos" / demo_key(task)


def solutions() -> dict:
    """Planner solutions by env id: ManiSkill's, updated with the project's own."""
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    from topic_rl.envs.solutions import SOLUTIONS

    return {**MP_SOLUTIONS, **SOLUTIONS}


def _plan_chunk(task, seeds: range, out_dir: Path) -> tuple[Path | None, int, list[str]]:
    """Run the planner on ``seeds``; record successes to ``out_dir/plan.h5``.

    Returns the file (``None`` when nothing succeeded), the successes, and the error of every
    seed whose solution raised (a planning failure, or a bug in the solution).
    """
    import gymnasium as gym
    from mani_skill.utils.wrappers.record import RecordEpisode

    solve = solutions().get(task.env_id)
    if solve is None:
        raise DemoGenerationError(
            f"{task.name}: no motion-planning solution for {task.env_id}; add one to "
            "topic_rl/envs/solutions or remove the task from the suite"
        )
    env = gym.make(
        task.env_id,
        obs_mode="none",
        control_mode="pd_joint_pos",
        render_mode="rgb_array",
        sim_backend="physx_cpu",
        max_episode_steps=task.max_episode_steps,
        **task.env_kwargs(),
    )
    env = RecordEpisode(env, output_dir=str(out_dir), trajectory_name="plan", save_video=False,
                        source_type="motionplanning", source_desc="topic_rl demo generation",
                        record_reward=False, save_on_reset=False)
    successes, errors = 0, []
    for seed in seeds:
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                res = solve(env, seed=seed, debug=False, vis=False)
        except Exception as err:  # noqa: BLE001 - a failed seed, as in ManiSkill's own tool
            errors.append(f"seed {seed}: {type(err).__name__}: {err}")
            res = -1
        ok = res != -1 and bool(res[-1]["success"].item())
        env.flush_trajectory(save=ok)
        successes += ok
    env.close()
    return (out_dir / "plan.h5" if successes else None), successes, errors


def _convert_chunk(task, plan_h5: Path) -> Path:
    """ManiSkill's replay tool: pd_joint_pos plans -> the suite's obs mode and controller."""
    from mani_skill.trajectory import replay_trajectory as rt

    from topic_rl.data.maniskill_fixes import patched_replay

    target = None if task.control_mode == "pd_joint_pos" else task.control_mode
    args = rt.Args(traj_path=str(plan_h5), obs_mode=task.obs_mode, target_control_mode=target,
                   save_traj=True, record_rewards=True, sim_backend="physx_cpu", num_envs=1)
    try:
        with contextlib.redirect_stdout(io.StringIO()), patched_replay():
            rt.main(args)
    except Exception as err:  # noqa: BLE001 - name the file and the task, keep the cause
        raise DemoGenerationError(
            f"{task.name}: ManiSkill's replay tool failed converting {plan_h5} to "
            f"{task.obs_mode}/{task.control_mode}: {type(err).__name__}: {err}"
        ) from err
    out = plan_h5.with_name(f"plan.{task.obs_mode}.{task.control_mode}.physx_cpu.h5")
    if not out.is_file():
        raise DemoGenerationError(f"{task.name}: replay_trajectory wrote no {out}")
    return out


def _initial_states(h5_path: Path) -> dict[int, dict]:
    """First recorded env state of each episode, by episode seed."""
    import h5py
    import numpy as np

    episodes = json.loads(h5_path.with_suffix(".json").read_text())["episodes"]
    out = {}
    with h5py.File(h5_path, "r") as f:
        for ep in episodes:
            states = {}
            f[f"traj_{ep['episode_id']}/env_states"].visititems(
                lambda name, obj, states=states: states.__setitem__(name, np.asarray(obj[0]))
                if hasattr(obj, "shape") else None)
            out[int(ep["episode_seed"])] = states
    return out


def verify_replay_starts(plan_h5: Path, converted_h5: Path) -> None:
    """Every converted demo starts where the planner demo of its seed started.

    Catches a replay recorder that saved another episode's steps in front of a demo (see
    :mod:`topic_rl.data.maniskill_fixes`), which nothing else in the files reveals.
    """
    import numpy as np

    plans, converted = _initial_states(plan_h5), _initial_states(converted_h5)
    for seed, states in converted.items():
        ref = plans.get(seed)
        if ref is None or ref.keys() != states.keys() or not all(
                np.allclose(ref[k], states[k], atol=1e-5) for k in ref):
            raise DemoGenerationError(
                f"{converted_h5}: the converted demo of seed {seed} does not start from that "
                "seed's initial state (the replay tool mixed episodes); not storing it"
            )


def _episode_flags(td: TensorDict) -> None:
    """Done flags of one stored demo: it ends, by success, at its last step and nowhere else.

    The replay tool's env runs under the task's registered time limit and ManiSkill marks
    every successful step terminated, so its flags mark steps inside the demo.
    """
    last = torch.zeros(td.batch_size + (1,), dtype=torch.bool)
    last[-1] = True
    nxt = td.get("next")
    nxt["done"], nxt["terminated"] = last, last.clone()
    nxt["truncated"] = torch.zeros_like(last)


def _chunk_td(task, converted_h5: Path) -> TensorDict | None:
    """The chunk's usable demos: successful and within the task's episode limit."""
    from topic_rl.data.h5 import read_maniskill_trajectories

    parts = []
    for ep, td in read_maniskill_trajectories(converted_h5):
        # a converted demo may take more steps than its plan; one the env's time limit would
        # cut short cannot be imitated to success
        if not ep.get("success", True) or len(td) > task.max_episode_steps:
            continue
        _episode_flags(td)
        td["seed"] = torch.full(td.batch_size, int(ep["episode_seed"]), dtype=torch.int64)
        parts.append(td)
    return torch.cat(parts) if parts else None


def generate_task(task, root: Path | None = None, progress=None, chunk_seeds: int | None = None) -> TaskReport:
    """Make (or find in the cache) the demos of one task; resumable at chunk granularity.

    ``chunk_seeds`` (default ``min(20, num_demos)``) is fixed by the task, so a resumed run
    cuts the same chunks as the first one.
    """
    import topic_rl.envs  # noqa: F401  (Vulkan, task registration)
    import topic_rl.envs.tasks  # noqa: F401

    root = root or cache_root()
    entry = demo_entry(task, root)
    cached = cached_report(entry)
    if cached is not None:
        return cached

    t0 = time.time()
    report = TaskReport(task=task.name, key=demo_key(task))
    work = root / "work" / report.key
    work.mkdir(parents=True, exist_ok=True)
    seeds = task.demo_seeds
    chunk_seeds = chunk_seeds or max(1, min(CHUNK_SEEDS, task.num_demos))
    chunks: list[Path] = []
    planner_errors: list[str] = []
    for c, start in enumerate(range(seeds.start, seeds.stop, chunk_seeds)):
        if report.kept >= task.num_demos:
            break
        chunk_seeds_range = range(start, min(start + chunk_seeds, seeds.stop))
        # named by its seeds: a resumed run with another chunk size cannot reuse it wrongly
        name = f"seeds_{chunk_seeds_range.start:07d}_{chunk_seeds_range.stop:07d}"
        chunk = work / name
        done = read_manifest(chunk)
        if done is None:
            scratch = work / f"scratch_{name}"
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir()
            plan_h5, n_plan, errors = _plan_chunk(task, chunk_seeds_range, scratch)
            if n_plan == 0 and len(errors) == len(chunk_seeds_range):
                # every seed raised: a broken solution, not bad luck
                raise DemoGenerationError(
                    f"{task.name}: the planner solution raised on every seed of "
                    f"{chunk_seeds_range.start}..{chunk_seeds_range.stop - 1}; first: {errors[0]}"
                )
            td = None
            if plan_h5:
                converted_h5 = _convert_chunk(task, plan_h5)
                verify_replay_starts(plan_h5, converted_h5)
                td = _chunk_td(task, converted_h5)
            n_conv = 0 if td is None else int(td["seed"].unique().numel())
            if td is None:  # an empty chunk still records that its seeds were tried
                td = TensorDict({"episode": torch.zeros(0, dtype=torch.int64)}, batch_size=[0])
            else:
                td["episode"] = torch.unique_consecutive(td["seed"], return_inverse=True)[1]
            save_demos(td, chunk, {"seeds": [chunk_seeds_range.start, chunk_seeds_range.stop],
                                   "planner_successes": n_plan, "converted": n_conv,
                                   "planner_errors": errors[:5]})
            shutil.rmtree(scratch, ignore_errors=True)
            done = read_manifest(chunk)
        report.seeds_tried += done["seeds"][1] - done["seeds"][0]
        report.planner_successes += done["planner_successes"]
        report.converted += done["converted"]
        planner_errors += done.get("planner_errors", [])
        if done["converted"]:
            chunks.append(chunk)
        if report.converted == 0 and report.planner_successes and c + 1 >= DEAD_CONVERSION_CHUNKS:
            raise DemoGenerationError(
                f"{task.name}: {report.planner_successes} planner demos, none of which replays "
                f"to success under {task.control_mode}; use a controller the planner's motion "
                "converts to (e.g. pd_joint_pos) or another solution for this task"
            )
        before = report.kept
        report.kept = min(report.converted, task.num_demos)
        if progress is not None and report.kept > before:
            progress.put((task.name, report.kept - before))

    if report.kept < task.num_demos:
        raise DemoGenerationError(
            f"{task.name}: only {report.converted} of {task.num_demos} demos after "
            f"{report.seeds_tried} planner seeds ({report.planner_successes} plans succeeded); "
            "raise demo_seed_budget in the suite file"
            + (f" (planner errors, e.g. {planner_errors[0]})" if planner_errors else "")
        )
    parts = [load_demos(c) for c in chunks]
    td = torch.cat([p.to_tensordict() for p in parts])
    # keep the first num_demos episodes in seed order, renumbered 0..num_demos-1
    seeds_in_order = torch.unique_consecutive(td["seed"])
    keep = torch.isin(td["seed"], seeds_in_order[: task.num_demos])
    td = td[keep]
    td["episode"] = torch.unique_consecutive(td["seed"], return_inverse=True)[1]
    report.transitions = int(td.batch_size[0])
    report.seconds = time.time() - t0
    save_demos(td, entry, {"task": task.name, "env_id": task.env_id, "obs_mode": task.obs_mode,
                           "control_mode": task.control_mode,
                           "seeds": seeds_in_order[: task.num_demos].tolist(),
                           "report": asdict(report)})
    shutil.rmtree(work, ignore_errors=True)
    return report


def cached_report(entry: Path) -> TaskReport | None:
    """The report of a complete, readable cache entry; ``None`` when it must be (re)made.

    A damaged entry (say, a truncated data file) is moved aside to ``<entry>.damaged-<time>``
    rather than deleted, and regenerated.
    """
    manifest = read_manifest(entry)
    if manifest is None:
        return None
    try:
        load_demos(entry)
    except DemoCacheError:
        entry.rename(entry.with_name(f"{entry.name}.damaged-{int(time.time())}"))
        return None
    return TaskReport(**{**manifest["report"], "cached": True})


def _worker(task, root, progress, library_log: Path) -> TaskReport:
    from topic_rl.logs import library_logs_to

    torch.set_num_threads(1)
    # each env start logs ManiSkill warnings (no CUDA renderer, actors without initial pose)
    library_logs_to(library_log)
    return generate_task(task, root, progress)


def library_log_path(root: Path | None = None) -> Path:
    """Where demo generation sends ManiSkill's and the other libraries' log records."""
    return (root or cache_root()) / "demos" / "library.log"


def generate_suite(suite, root: Path | None = None, workers: int = 2, tasks=None) -> list[TaskReport]:
    """Generate every task's demos, ``workers`` tasks at a time, with one progress bar."""
    from tqdm import tqdm

    root = root or cache_root()
    todo = [suite.task(t) for t in tasks] if tasks else list(suite.tasks)
    reports: dict[str, TaskReport] = {}
    pending = []
    for t in todo:
        cached = cached_report(demo_entry(t, root))
        if cached is not None:
            reports[t.name] = cached
        else:
            pending.append(t)
    total = sum(t.num_demos for t in pending)
    errors = []
    # children inherit it: ManiSkill's own bars would interleave with ours
    os.environ.setdefault("TQDM_DISABLE", "1")
    if pending:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager:
            queue = manager.Queue()
            bar = tqdm(total=total, desc=f"demos {suite.name}", unit="demo", dynamic_ncols=True,
                       disable=False)
            with ProcessPoolExecutor(max_workers=max(1, min(workers, len(pending))), mp_context=ctx) as pool:
                futures = {pool.submit(_worker, t, root, queue, library_log_path(root)): t
                           for t in pending}
                remaining = set(futures)
                try:
                    _collect(remaining, futures, queue, bar, reports, errors)
                except BaseException:  # interrupted (Ctrl-C, SIGTERM): no worker may go on generating
                    _terminate_workers(pool)
                    raise
                while not queue.empty():
                    bar.update(queue.get()[1])
            bar.close()
    if errors:
        raise DemoGenerationError("demo generation failed for:\n  " + "\n  ".join(errors))
    return [reports[t.name] for t in todo]


def _collect(remaining, futures, queue, bar, reports, errors) -> None:
    """Follow the workers' progress until every task's future is done."""
    while remaining:
        while not queue.empty():
            name, n = queue.get()
            bar.update(n)
            bar.set_postfix_str(name)
        finished = [f for f in remaining if f.done()]
        for f in finished:
            remaining.discard(f)
            t = futures[f]
            try:
                reports[t.name] = f.result()
            except Exception as err:  # noqa: BLE001 - report every task's failure
                errors.append(f"{t.name}: {err}")
        if remaining:
            time.sleep(0.2)


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """Stop ``pool``'s worker processes now: ``shutdown`` alone waits for the running tasks,
    and a worker whose parent was killed would go on generating (and taking a core) unseen.
    What a stopped worker had not finished is not in the cache: the next run makes it."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def format_reports(reports: list[TaskReport]) -> str:
    rows = ["| task | demos | planner success | conversion yield | transitions | seconds | cached |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in reports:
        rows.append(f"| {r.task} | {r.kept} | {r.planner_successes}/{r.seeds_tried} "
                    f"({r.planner_success_rate:.2f}) | {r.converted}/{r.planner_successes} "
                    f"({r.conversion_yield:.2f}) | {r.transitions} | {r.seconds:.1f} | {r.cached} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Generate a suite's expert demonstrations.")
    parser.add_argument("--suite", required=True, help="suite YAML, e.g. envs/mini.yaml")
    parser.add_argument("--workers", type=int, default=2, help="tasks generated in parallel")
    parser.add_argument("--tasks", nargs="*", help="only these tasks (names)")
    parser.add_argument("--cache", type=Path, default=None, help="cache root (default $TOPIC_RL_CACHE)")
    parser.add_argument("--json", action="store_true", help="print the reports as JSON too")
    args = parser.parse_args(argv)

    from topic_rl.envs.suite import SuiteError, load_suite

    # a kill (SIGTERM) unwinds like Ctrl-C, so that generate_suite stops its workers too
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        suite = load_suite(args.suite)
        t0 = time.time()
        reports = generate_suite(suite, args.cache, args.workers, args.tasks)
    except (SuiteError, FileNotFoundError, KeyError, DemoCacheError, DemoGenerationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(format_reports(reports))
    print(f"total: {sum(r.kept for r in reports)} demos, {time.time() - t0:.1f} s wall; cache "
          f"{(args.cache or cache_root()) / 'demos'}; library messages in {library_log_path(args.cache)}")
    if args.json:
        print(json.dumps([asdict(r) for r in reports]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
