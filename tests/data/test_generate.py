import shutil
from pathlib import Path

import pytest
import torch

import topic_rl.data.generate as gen
from topic_rl.data.generate import demo_entry, generate_task
from topic_rl.data.store import DemoCacheError, load_demos, read_manifest
from topic_rl.envs import make_env


def test_generation_end_to_end(demo_cache, tiny_suite):
    for task in tiny_suite.tasks:
        td = load_demos(demo_entry(task, demo_cache))
        manifest = read_manifest(demo_entry(task, demo_cache))
        assert manifest["num_episodes"] == task.num_demos == 2
        assert manifest["report"]["kept"] == 2
        assert td["action"].shape[-1] == 7  # pd_ee_delta_pose
        # every stored episode ends in success (only successful demos are kept), and the
        # done flags mark exactly the last step of each episode
        last = torch.cat([td["step"][1:] == 0, torch.tensor([True])])
        assert td["next", "success"][last].all()
        assert torch.equal(td["next", "done"].squeeze(-1), last)
        assert torch.equal(td["next", "terminated"].squeeze(-1), last)
        assert not td["next", "truncated"].any()
        assert (td["step"][last] + 1 <= task.max_episode_steps).all()
        assert td["episode"].unique().tolist() == [0, 1]


def test_library_messages_go_to_the_cache_log(demo_cache):
    # ManiSkill warns at every env start of a worker (PushCube's goal_region has no initial
    # pose); those records land in the cache's library log, not on the terminal
    log = gen.library_log_path(demo_cache).read_text()
    assert "No initial pose set for actor builder of goal_region" in log


def test_cached_generation_is_reused(demo_cache, tiny_suite):
    report = generate_task(tiny_suite.task("PushCube"), demo_cache)
    assert report.cached and report.kept == 2


def test_stored_actions_replay_to_success_and_success_matches_maniskill(demo_cache, tiny_suite):
    task = tiny_suite.task("PickCube")
    td = load_demos(demo_entry(task, demo_cache))
    env = make_env(task, tiny_suite)
    for ep in range(2):
        demo = td[td["episode"] == ep]
        obs = env.reset(env.reset().empty().set("episode_seed", demo["seed"][0]))
        # the env's observation entries are those of the stored demos
        assert set(obs["observation"].keys(True, True)) == set(demo["observation"].keys(True, True))
        assert torch.allclose(obs["observation", "agent", "qpos"], demo["observation", "agent", "qpos"][0], atol=1e-5)
        successes = []
        for t in range(len(demo)):
            obs = env.step(obs.set("action", demo["action"][t]))["next"]
            maniskill = env.base_env.evaluate()["success"].item()
            assert obs["success"].item() == maniskill
            successes.append(obs["success"].item())
            if obs["done"].item():
                break
        assert any(successes), f"episode {ep} did not reproduce success"
    env.close()


def test_resume_after_interrupted_generation(tmp_path, tiny_suite, monkeypatch):
    task = tiny_suite.task("PushCube")
    calls = []
    real_plan = gen._plan_chunk

    def crashing_plan(task_, seeds, out_dir):
        calls.append(seeds.start)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")  # the run dies in its second chunk
        return real_plan(task_, seeds, out_dir)

    monkeypatch.setattr(gen, "_plan_chunk", crashing_plan)
    with pytest.raises(KeyboardInterrupt):
        generate_task(task, tmp_path, chunk_seeds=1)
    work = tmp_path / "work" / gen.demo_key(task)
    assert (work / "seeds_0000000_0000001" / "topic_rl_demos.json").is_file()
    # as if killed while writing the second chunk: data on disk, no manifest yet
    half = work / "seeds_0000001_0000002.partial"
    shutil.copytree(work / "seeds_0000000_0000001", half)
    (half / "topic_rl_demos.json").unlink()
    entry = demo_entry(task, tmp_path)
    assert read_manifest(entry) is None  # nothing complete to read back
    with pytest.raises(DemoCacheError, match="no complete demo entry"):
        load_demos(entry)

    monkeypatch.setattr(gen, "_plan_chunk", lambda *a: (calls.append(a[1].start), real_plan(*a))[1])
    report = generate_task(task, tmp_path, chunk_seeds=1)
    assert calls == [0, 1, 1]  # chunk 0 was kept, chunk 1 redone
    resumed = load_demos(entry).to_tensordict()

    fresh_root = tmp_path / "fresh"
    generate_task(task, fresh_root, chunk_seeds=1)
    fresh = load_demos(demo_entry(task, fresh_root)).to_tensordict()
    assert report.kept == 2
    assert (resumed == fresh).all()
    shutil.rmtree(fresh_root)


def test_seed_budget_exhausted(tmp_path, tiny_suite, monkeypatch):
    from dataclasses import replace

    task = replace(tiny_suite.task("PushCube"), num_demos=3, demo_seed_budget=3)
    monkeypatch.setattr(gen, "_plan_chunk", lambda t, seeds, out: (None, 0, []))
    with pytest.raises(gen.DemoGenerationError, match="raise demo_seed_budget"):
        generate_task(task, tmp_path, chunk_seeds=2)


def test_cli_reports(demo_cache, tiny_suite_path, capsys):
    rc = gen.main(["--suite", str(tiny_suite_path), "--cache", str(demo_cache)])
    out = capsys.readouterr().out
    assert rc == 0
    row = next(line for line in out.splitlines() if line.startswith("| PushCube |"))
    assert row.startswith("| PushCube | 2 |") and row.endswith("| True |")  # reused


def test_cli_bad_suite(tmp_path, capsys):
    bad = tmp_path / "s.yaml"
    bad.write_text("name: s\ntasks: 3\n")
    assert gen.main(["--suite", str(bad)]) == 2
    assert f"{bad}: tasks: expected" in capsys.readouterr().err


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(stat.parent.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_killed_generation_leaves_no_worker_generating(tmp_path, tiny_suite_path):
    import signal
    import subprocess
    import sys
    import time

    script = Path(__file__).resolve().parents[2] / "tools" / "make_demos.py"
    proc = subprocess.Popen([sys.executable, str(script), "--suite", str(tiny_suite_path), "--cache",
                             str(tmp_path), "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    workers: set[int] = set()
    while len(workers) < 3 and time.time() < deadline:  # the queue's manager and two task workers
        time.sleep(0.5)
        workers = _children(proc.pid)
        assert proc.poll() is None, proc.stderr.read().decode()
    assert len(workers) >= 3, "the generation never started its workers"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    deadline = time.time() + 30
    while any(_alive(p) for p in workers) and time.time() < deadline:
        time.sleep(0.5)
    assert not any(_alive(p) for p in workers), "a worker outlived the killed generation"


def test_demo_key_follows_only_the_solution_modules_a_task_uses():
    """A task solved by one of our planners is keyed by its own module and the package modules
    it imports: editing PokeCube's planner regenerates PokeCube, not DrawSVG or the peg."""
    from topic_rl.envs import load_suite

    suite = load_suite("envs/fsail15.yaml")
    names = {t.name: {p.name for p in gen._source_files(t)} for t in suite.tasks}
    assert {"poke_cube.py", "_planning.py"} <= names["PokeCube"]
    assert "roll_ball.py" not in names["PokeCube"] and "draw_svg.py" not in names["PokeCube"]
    assert {"draw_svg.py", "draw_triangle.py"} <= names["DrawSVG"]  # it reads the triangle's constants
    assert "poke_cube.py" not in names["PegInsertionSide"]
    assert names["PickCube"] == {"maniskill_fixes.py", "pick_cube.py"}  # ManiSkill's planner
