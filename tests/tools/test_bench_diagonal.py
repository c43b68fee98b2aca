import json
import sys
from argparse import Namespace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

from bench_diagonal import run_one, summarize  # noqa: E402


def test_the_diagonal_is_summarised_per_shot_count_and_draw():
    runs = [{"task": t, "shots": n, "shot_seed": d, "success": s}
            for t, n, d, s in [("A", 1, 0, 1.0), ("A", 1, 1, 0.0), ("B", 1, 0, 0.5), ("B", 1, 1, 0.5),
                               ("A", 5, 0, 1.0), ("A", 5, 1, 1.0), ("B", 5, 0, 0.0), ("B", 5, 1, 1.0)]]
    out = summarize(runs, ["A", "B"], [1, 5], [0, 1])
    assert out["1"] == {"mean": 0.5, "draw_means": [0.75, 0.25], "tasks": {"A": [1.0, 0.0], "B": [0.5, 0.5]}}
    assert out["5"]["mean"] == 0.75 and out["5"]["draw_means"] == [0.5, 1.0]


def test_a_stored_run_is_read_back_and_a_failed_one_names_its_log(tmp_path):
    stored = {"task": "A", "shots": 1, "shot_seed": 0, "success": 0.25}
    (tmp_path / "A_1shot_draw0.json").write_text(json.dumps(stored))
    args = Namespace(out=tmp_path, suite="envs/mini.yaml", base_policy=str(tmp_path / "none.pt"))
    assert run_one("A", 1, 0, args, []) == stored  # resumed: nothing run
    with pytest.raises(SystemExit, match="A_1shot_draw1.log"):
        run_one("A", 1, 1, args, [])  # the tool refuses the missing base policy
    assert not (tmp_path / "A_1shot_draw1.json").exists()  # nothing half-written kept
