import json

import pytest

from topic_rl.fsail.report import load_results, session_table, summarize, task_table, write_report


def _result(method, seed, acc, reference=False):
    per_session = [sum(v for v in row if v is not None) / sum(v is not None for v in row) for row in acc]
    return {"suite": "toy", "shots": 1, "method": method, "seed": seed, "complete": True,
            "reference": reference, "tasks": ["A", "B", "C"], "task_session": [0, 0, 1],
            "acc_matrix": acc, "metrics": {
                "per_session_acc": per_session, "average_acc": sum(per_session) / len(per_session),
                "average_acc_std": 0.0, "forgetting": 0.1, "bwt": -0.1, "fwt": 0.5, "nbt": 0.1, "auc": 0.4}}


def test_tables_and_files(tmp_path):
    runs = [
        _result("finetune", 0, [[0.8, 0.6, None], [0.2, 0.0, 0.4]]),
        _result("finetune", 1, [[0.6, 0.6, None], [0.0, 0.2, 0.2]]),
        _result("replay", 0, [[0.8, 0.6, None], [0.6, 0.4, 0.2]]),
        _result("joint", 0, [[0.8, 0.6, None], [0.8, 0.6, 0.8]], reference=True),
    ]
    for i, r in enumerate(runs):
        path = tmp_path / f"run{i}" / "results.json"
        path.parent.mkdir()
        path.write_text(json.dumps(r))
    (tmp_path / "partial").mkdir()
    (tmp_path / "partial" / "results.json").write_text(json.dumps({**runs[0], "complete": False}))
    assert len(load_results(tmp_path)) == 4  # the incomplete run is left out

    summary = summarize({"finetune": runs[:2], "replay": runs[2:3], "joint": runs[3:]})
    # finetune: sessions 0.65 and 0.1667 over seeds -> Average Acc. 0.4083
    assert summary["finetune"]["per_session"][0] == pytest.approx((0.65, 0.05))
    assert summary["finetune"]["average_acc"][0] == pytest.approx((0.7 + 0.2 + 0.6 + 0.4 / 3) / 4)
    assert summary["replay"]["final_improv"] == pytest.approx(
        summary["replay"]["average_acc"][0] - summary["finetune"]["average_acc"][0])
    md = session_table(summary, "t")
    assert md.index("| finetune |") < md.index("| replay |") < md.index("| joint (reference: all data) |")
    assert "65.0 ± 5.0" in md
    # new task C in session 1 (0.4, 0.2 over seeds), base tasks A, B after it; computed from
    # the matrix since these results.json files carry no such metric
    assert summary["finetune"]["new_task_acc"][0] == pytest.approx(0.3)
    assert summary["finetune"]["base_final_acc"][0] == pytest.approx((0.1 + 0.1) / 2)
    assert "New tasks, in their session" in md and "| 30.0 ± 10.0 | 10.0 ± 0.0 |" in md
    # replay and joint ran one seed: their rows say so and carry no spread (a ± 0.0 would read as agreement)
    assert "| Method | Seeds | 0 |" in md and "| finetune | 2 | 65.0 ± 5.0 |" in md
    replay_row = next(line for line in md.splitlines() if line.startswith("| replay |"))
    assert replay_row.startswith("| replay | 1 | 70.0 | 40.0 |") and "±" not in replay_row
    one_seed = session_table({m: summary[m] for m in ("replay", "joint")}, "t")
    assert "Seeds" not in one_seed and "±" not in one_seed
    tex = session_table(summary, "t", latex=True)
    assert "\\begin{tabular}" in tex and "$\\pm$" in tex
    per_task = task_table(runs[:2], "t")
    assert "| C | 1 | – | 30.0 |" in per_task

    paths = write_report(tmp_path)
    assert {p.name for p in paths} >= {"sessions_toy_1shot.md", "curves_toy_1shot.png",
                                       "heatmap_toy_1shot_joint.png", "report.md"}
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad/results.json: not valid JSON"):
        load_results(tmp_path)


def test_command_line_writes_the_report_and_names_an_empty_folder(tmp_path, capsys):
    from topic_rl.fsail.report import main

    with pytest.raises(FileNotFoundError, match="no complete results.json"):
        main([str(tmp_path)])
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "results.json").write_text(json.dumps(_result("finetune", 0, [[0.8, 0.6, None], [0.2, 0.0, 0.4]])))
    main([str(tmp_path)])
    assert "| finetune |" in (tmp_path / "report" / "sessions_toy_1shot.md").read_text()
    assert str(tmp_path / "report" / "report.md") in capsys.readouterr().out


def test_ablation_table_groups_by_method_and_value():
    from topic_rl.fsail.report import ablation_table

    runs = []
    for lam, acc in ((0.2, 0.6), (0.5, 0.4), (0.2, 0.8)):
        r = _result("topic", 0, [[acc, acc, None], [acc, acc, acc]])
        r["config"] = {"method": {"options": {"lambda1": lam}}}
        runs.append(r)
    table = ablation_table(runs, "method.options.lambda1", "t")
    assert "| topic | 0.2 | 70.0 ± 10.0 (n=2) |" in table
    assert "| topic | 0.5 | 40.0 ± 0.0 (n=1) |" in table
