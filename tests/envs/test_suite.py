from pathlib import Path

import pytest

from topic_rl.envs.suite import SuiteError, load_suite

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["mini", "mini_near", "fsail15"])
def test_shipped_suites_load(name):
    suite = load_suite(REPO / "envs" / f"{name}.yaml")
    assert suite.base_tasks and suite.incremental_tasks
    for task in suite.tasks:
        assert len(task.paraphrases) >= 3
        assert set(task.demo_seeds).isdisjoint(task.eval_seeds)
        assert suite.instructions[task.instruction_id] == task.instruction
        assert suite.task_of_instruction(task.paraphrase_ids[-1]) is task
        # held-out wordings for the lookup bench and eval.instructions=paraphrase
        assert len(task.eval_paraphrases) >= 3
        assert [suite.instructions[i] for i in task.eval_paraphrase_ids] == list(task.eval_paraphrases)
        assert suite.task_of_instruction(task.eval_paraphrase_ids[0]) is task
    # they come after every training instruction: adding some moves no other id
    first_held_out = min(i for t in suite.tasks for i in t.eval_paraphrase_ids)
    assert first_held_out == sum(1 + len(t.paraphrases) for t in suite.tasks)
    if name == "fsail15":
        assert (len(suite.base_tasks), len(suite.incremental_tasks)) == (10, 5)


def test_mini_near_shares_fsail15s_demos():
    from topic_rl.data.generate import demo_key

    near, full = (load_suite(REPO / "envs" / f"{n}.yaml") for n in ("mini_near", "fsail15"))
    for task in near.tasks:  # same task and demo settings: the same cache entries
        assert demo_key(task) == demo_key(full.task(task.name)), task.name


def test_with_base_tasks_keeps_the_first_k():
    suite = load_suite(REPO / "envs" / "mini_near.yaml")
    two = suite.with_base_tasks(2)
    assert [t.name for t in two.base_tasks] == [t.name for t in suite.base_tasks[:2]]
    assert two.incremental_tasks == suite.incremental_tasks and two.name == "mini_near-base2"
    assert two.instructions == suite.instructions  # indices line up with the full suite
    assert suite.with_base_tasks(len(suite.base_tasks)) is suite  # all of them: the suite itself
    with pytest.raises(ValueError, match="base_tasks=0"):
        suite.with_base_tasks(0)


def _write(tmp_path, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


GOOD_TASK = """
  - name: PushCube
    env_id: PushCube-v1
    split: base
    instruction: push it
    paraphrases: [a, b, c]
"""
DEFAULTS = """
name: bad
defaults:
  obs_mode: state
  control_mode: pd_joint_pos
  max_episode_steps: 100
  num_demos: 10
  demo_seed: 0
  demo_seed_budget: 100
  eval_seed: 1000
  eval_episodes: 5
  eval_repeats: 2
tasks:
"""


def test_valid_minimal_suite(tmp_path):
    suite = load_suite(_write(tmp_path, DEFAULTS + GOOD_TASK))
    assert suite.task("PushCube").max_episode_steps == 100
    assert suite.instructions == ("push it", "a", "b", "c")
    assert suite.task("PushCube").executor == ()


def test_a_tasks_executor_settings_reach_its_key_pose_env(tmp_path):
    from topic_rl.envs.factory import make_env
    from topic_rl.envs.keypose_env import ExecutorConfig

    text = (DEFAULTS.replace("obs_mode: state", "obs_mode: state_dict")
            .replace("pd_joint_pos", "pd_ee_delta_pose") + GOOD_TASK + "    executor: {max_step_m: 0.02}\n")
    suite = load_suite(_write(tmp_path, text))
    task = suite.task("PushCube")
    assert task.executor == (("max_step_m", 0.02),)
    env = make_env(task, suite, executor=ExecutorConfig(settle_steps=3))
    try:  # the task's own field over the evaluation's settings, the rest as the evaluation set them
        assert env.cfg == ExecutorConfig(settle_steps=3, max_step_m=0.02)
    finally:
        env.close()


@pytest.mark.parametrize(
    "text, field, expected",
    [
        (DEFAULTS.replace("  max_episode_steps: 100\n", "") + GOOD_TASK,
         "tasks[0] (PushCube).max_episode_steps", "positive integer"),
        (DEFAULTS + GOOD_TASK.replace("split: base", "split: later"),
         "tasks[0] (PushCube).split", "one of ('base', 'incremental')"),
        (DEFAULTS + GOOD_TASK.replace("[a, b, c]", "[a, b]"),
         "tasks[0] (PushCube).paraphrases", "at least 3"),
        (DEFAULTS.replace("max_episode_steps: 100", "max_episode_steps: soon") + GOOD_TASK,
         "tasks[0] (PushCube).max_episode_steps", "positive integer"),
        (DEFAULTS.replace("eval_seed: 1000", "eval_seed: 50") + GOOD_TASK,
         "tasks[0] (PushCube).eval_seed", "disjoint from the demo seeds"),
        (DEFAULTS + GOOD_TASK + "    colour: red\n", "tasks[0] (PushCube).colour", "one of the task fields"),
        ("name: bad\ntasks: []\n", "tasks", "non-empty list"),
        (DEFAULTS + GOOD_TASK + "    eval_paraphrases: [a, d]\n", "tasks[0] (PushCube).eval_paraphrases",
         "none equal to the instruction or one of its paraphrases"),
        (DEFAULTS + GOOD_TASK.replace("split: base", "split: incremental"), "tasks",
         "at least one task with split: base"),
        (DEFAULTS + GOOD_TASK + "    executor: {max_speed: 2}\n", "tasks[0] (PushCube).executor.max_speed",
         "one of the executor fields"),
        (DEFAULTS + GOOD_TASK + "    executor: {max_step_m: -0.01}\n", "tasks[0] (PushCube).executor",
         "executor.max_step_m must be positive"),
        (DEFAULTS + GOOD_TASK + "    executor: fast\n", "tasks[0] (PushCube).executor", "a mapping of key-pose"),
    ],
)
def test_suite_errors_name_file_field_and_form(tmp_path, text, field, expected):
    path = _write(tmp_path, text)
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {field}: expected"), msg
    assert expected in msg


def test_incremental_pool_must_cover_shots(tmp_path):
    text = DEFAULTS + GOOD_TASK + GOOD_TASK.replace("PushCube", "PullCube").replace(
        "split: base", "split: incremental\n    num_demos: 3").replace("[a, b, c]", "[d, e, f]").replace(
        "push it", "pull it")
    with pytest.raises(SuiteError, match=r"num_demos: expected a shot pool of at least max\(shots\)=5"):
        load_suite(_write(tmp_path, text))


def test_missing_suite_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such suite file"):
        load_suite(tmp_path / "nope.yaml")


def test_malformed_yaml(tmp_path):
    with pytest.raises(SuiteError, match="expected valid YAML"):
        load_suite(_write(tmp_path, "name: [unclosed\n"))


def test_a_typo_in_an_env_id_names_the_file_the_task_and_the_nearest_ids(tmp_path):
    path = _write(tmp_path, DEFAULTS + GOOD_TASK.replace("PushCube-v1", "PushCub-v1"))
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: tasks[0] (PushCube).env_id: expected an env id registered with ManiSkill")
    assert "did you mean 'PushCube-v1'" in msg and msg.endswith("got 'PushCub-v1'")


def test_the_projects_own_env_ids_are_registered(tmp_path):
    suite = load_suite(_write(tmp_path, DEFAULTS + GOOD_TASK.replace("PushCube-v1", "UnstackCube-v1")))
    assert suite.task("PushCube").env_id == "UnstackCube-v1"
