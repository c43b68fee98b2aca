"""Paper-style reports from ``results.json`` files: tables (Markdown, LaTeX) and plots (PNG).

- :func:`session_table`: methods x sessions, Average Acc., Final Improv. against a named
  baseline (the paper's Tables 1 and 2), mean ± std over training seeds, in percent.
- :func:`task_table`: tasks x sessions for one method (the paper's Tables 10 and 11).
- :func:`plot_curves` and :func:`plot_heatmap`: per-session accuracy of every method, and
  one method's per-task accuracy matrix.
- :func:`write_report`: all of them for every (suite, shots) found under a folder.
- :class:`GridReportCallback`: a Hydra callback that writes the report when a multirun ends,
  whichever launcher ran the jobs.

The references are no continual methods: ``joint`` sees every session's data, ``frozen`` is
the base policy never trained again (what keeping the base tasks and learning nothing scores);
tables mark them and Final Improv. is never measured against them.

Example:
    >>> from topic_rl.fsail.report import write_report  # doctest: +SKIP
    >>> paths = write_report("outputs/fsail/mini")  # doctest: +SKIP

From a shell, e.g. for a grid that ran as several sweeps into one folder::

    python -m topic_rl.fsail.report outputs/fsail/fsail15 [--baseline finetune]
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

from hydra.experimental.callback import Callback

METHOD_ORDER = ("finetune", "replay", "ewc", "sprompts", "lora", "packnet", "tsp", "topic", "joint", "frozen")
REFERENCE_LABELS = {"joint": "all data", "frozen": "nothing trained after the base"}


def load_results(root: str | Path) -> list[dict]:
    """Every complete ``results.json`` under ``root``."""
    out = []
    for path in sorted(Path(root).rglob("results.json")):
        try:
            result = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err}); delete it and rerun that job") from None
        if result.get("complete") and "acc_matrix" in result:
            result["_path"] = str(path)
            out.append(result)
    return out


def _mean_std(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if v is not None]
    if not values:
        return math.nan, math.nan
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / len(values))


def _order(methods) -> list[str]:
    return sorted(methods, key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else 99, m))


def group(results: list[dict]) -> dict:
    """``{(suite, shots): {method: [result per seed]}}``."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for r in results:
        out[(r["suite"], r["shots"])][r["method"]].append(r)
    return out


def _metric(result: dict, key: str) -> float:
    """A run's metric; computed from its accuracy matrix where its results.json predates it."""
    if key in result["metrics"]:
        return result["metrics"][key]
    import torch

    from topic_rl.fsail.metrics import compute_metrics

    acc = torch.tensor([[float("nan") if v is None else v for v in row] for row in result["acc_matrix"]])
    return compute_metrics(acc, result["task_session"])[key]


def summarize(runs: dict[str, list[dict]], baseline: str = "finetune") -> dict:
    """Per method: per-session and Average Acc. mean/std over seeds, Final Improv."""
    summary = {}
    for method, rs in runs.items():
        sessions = len(rs[0]["metrics"]["per_session_acc"])
        per_session = [_mean_std([r["metrics"]["per_session_acc"][t] for r in rs]) for t in range(sessions)]
        summary[method] = {
            "seeds": sorted(r["seed"] for r in rs),
            "reference": any(r.get("reference") for r in rs),
            "per_session": per_session,
            "average_acc": _mean_std([r["metrics"]["average_acc"] for r in rs]),
            "average_acc_eval_std": _mean_std([r["metrics"]["average_acc_std"] for r in rs])[0],
            **{k: _mean_std([r["metrics"][k] for r in rs]) for k in ("forgetting", "bwt", "fwt", "nbt", "auc")},
            **{k: _mean_std([_metric(r, k) for r in rs]) for k in ("new_task_acc", "base_final_acc")},
        }
    if baseline in summary:
        base = summary[baseline]["average_acc"][0]
        for s in summary.values():
            s["final_improv"] = s["average_acc"][0] - base
    return summary


def _pct(v: float) -> str:
    return "–" if v is None or math.isnan(v) else f"{100 * v:.1f}"


def _pm(ms: tuple[float, float], latex: bool = False) -> str:
    m, s = ms
    if math.isnan(m):
        return "–"
    return f"{_pct(m)} $\\pm$ {_pct(s)}" if latex else f"{_pct(m)} ± {_pct(s)}"


def session_table(summary: dict, title: str, baseline: str = "finetune", latex: bool = False) -> str:
    """Methods x sessions, Average Acc., Final Improv. (percent; ± std over training seeds,
    left out for a method with a single seed), then the two numbers Average Acc. hides: the
    new tasks in the session that brought them, and the base tasks after the last one. Where
    the methods ran different numbers of seeds, a column says how many each ran."""
    methods = _order(summary)
    counts = {m: len(summary[m]["seeds"]) for m in methods}
    mixed = len(set(counts.values())) > 1
    sessions = max(len(s["per_session"]) for s in summary.values())
    header = ["Method", *(["Seeds"] if mixed else []), *[str(t) for t in range(sessions)], "Average Acc.",
              f"Final Improv. (vs {baseline})", "New tasks, in their session", "Base tasks, at the end"]
    rows = []
    for m in methods:
        s = summary[m]
        pm = _pm if counts[m] > 1 else (lambda v, latex=False: _pct(v[0]))  # noqa: E731  (one seed: no spread)
        label = f"{m} (reference: {REFERENCE_LABELS.get(m, 'not continual')})" if s["reference"] else m
        improv = s.get("final_improv")
        improv_s = "–" if improv is None or m == baseline or s["reference"] else f"{100 * improv:+.1f}"
        rows.append([label, *([str(counts[m])] if mixed else []), *[pm(v, latex) for v in s["per_session"]],
                     pm(s["average_acc"], latex), improv_s, pm(s["new_task_acc"], latex),
                     pm(s["base_final_acc"], latex)])
    return _render(header, rows, title, latex)


def task_table(runs: list[dict], title: str, latex: bool = False) -> str:
    """One method's tasks x sessions (percent, mean over training seeds)."""
    tasks, intro = runs[0]["tasks"], runs[0]["task_session"]
    sessions = len(runs[0]["acc_matrix"])
    header = ["Task", "Session", *[str(t) for t in range(sessions)]]
    rows = []
    for i, name in enumerate(tasks):
        cells = [_pct(_mean_std([r["acc_matrix"][t][i] for r in runs])[0]) for t in range(sessions)]
        rows.append([name, str(intro[i]), *cells])
    means = [_pct(_mean_std([r["metrics"]["per_session_acc"][t] for r in runs])[0]) for t in range(sessions)]
    rows.append(["**mean over seen tasks**" if not latex else "mean over seen tasks", "", *means])
    return _render(header, rows, title, latex)


def _render(header: list[str], rows: list[list[str]], title: str, latex: bool) -> str:
    if latex:
        esc = lambda x: x.replace("_", "\\_").replace("%", "\\%").replace("±", "$\\pm$")  # noqa: E731
        lines = [f"% {title}", "\\begin{tabular}{l" + "c" * (len(header) - 1) + "}", "\\toprule",
                 " & ".join(esc(h) for h in header) + " \\\\", "\\midrule"]
        lines += [" & ".join(esc(c) for c in row) + " \\\\" for row in rows]
        lines += ["\\bottomrule", "\\end{tabular}", ""]
        return "\n".join(lines)
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _pyplot():
    """``matplotlib.pyplot`` on the file-only Agg backend (no display on these machines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_curves(summary: dict, path: Path, title: str) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in _order(summary):
        ps = summary[m]["per_session"]
        x = list(range(len(ps)))
        mean = [100 * v[0] for v in ps]
        std = [100 * v[1] for v in ps]
        line = ax.plot(x, mean, marker="o", label=m + (" (reference)" if summary[m]["reference"] else ""),
                       linestyle="--" if summary[m]["reference"] else "-")[0]
        ax.fill_between(x, [a - b for a, b in zip(mean, std)], [a + b for a, b in zip(mean, std)],
                        color=line.get_color(), alpha=0.15)
    ax.set_xlabel("session")
    ax.set_ylabel("accuracy over seen tasks (%)")
    ax.set_title(title)
    ax.set_xticks(range(max(len(s["per_session"]) for s in summary.values())))
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_heatmap(runs: list[dict], path: Path, title: str) -> Path:
    import numpy as np

    plt = _pyplot()
    tasks = runs[0]["tasks"]
    sessions = len(runs[0]["acc_matrix"])
    grid = np.full((len(tasks), sessions), np.nan)
    for i in range(len(tasks)):
        for t in range(sessions):
            grid[i, t] = _mean_std([r["acc_matrix"][t][i] for r in runs])[0]
    fig, ax = plt.subplots(figsize=(1.2 + 0.8 * sessions, 0.9 + 0.4 * len(tasks)))
    im = ax.imshow(100 * grid, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i in range(len(tasks)):
        for t in range(sessions):
            if not np.isnan(grid[i, t]):
                ax.text(t, i, f"{100 * grid[i, t]:.0f}", ha="center", va="center", fontsize=7,
                        color="white" if grid[i, t] < 0.6 else "black")
    ax.set_xticks(range(sessions))
    ax.set_yticks(range(len(tasks)), tasks, fontsize=7)
    ax.set_xlabel("after session")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="success (%)")
    return _save(fig, path)


def plot_similarity(result: dict, path: Path, title: str) -> Path:
    """The prompt-similarity heatmap between every task's node (the paper's Fig. 6)."""
    import numpy as np

    plt = _pyplot()
    names = result["extras"]["graph_nodes"]
    sim = np.array(result["extras"]["prompt_similarity"])
    fig, ax = plt.subplots(figsize=(1.5 + 0.5 * len(names), 1.2 + 0.5 * len(names)))
    im = ax.imshow(sim, vmin=-1, vmax=1, cmap="coolwarm")
    for i in range(len(names)):
        for j in range(len(names)):
            ax.text(j, i, f"{sim[i, j]:.2f}", ha="center", va="center", fontsize=6)
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_title(title, fontsize=8, wrap=True)
    fig.colorbar(im, ax=ax, label="cosine similarity of prompt descriptors")
    return _save(fig, path)


def write_report(root: str | Path, out: str | Path | None = None, baseline: str = "finetune") -> list[Path]:
    """Tables and plots for every (suite, shots) under ``root``; returns the files written."""
    root = Path(root)
    out = Path(out) if out is not None else root / "report"
    results = load_results(root)
    if not results:
        raise FileNotFoundError(f"{root}: no complete results.json found; run the grid first")
    out.mkdir(parents=True, exist_ok=True)
    written, markdown, summaries = [], [], {}
    for (suite, shots), runs in sorted(group(results).items()):
        tag = f"{suite}_{shots}shot"
        summary = summarize(runs, baseline)
        summaries[tag] = summary
        seeds = sorted({r["seed"] for rs in runs.values() for r in rs})
        spread = "mean ± std over seeds" if len(seeds) > 1 else f"seed {seeds[0]} only"
        title = f"{suite}, {shots}-shot: accuracy (%) after each session, {spread}"
        md = session_table(summary, title, baseline)
        markdown.append(md)
        for ext, text in (("md", md), ("tex", session_table(summary, title, baseline, latex=True))):
            written.append(out / f"sessions_{tag}.{ext}")
            written[-1].write_text(text)
        written.append(plot_curves(summary, out / f"curves_{tag}.png", f"{suite}, {shots}-shot"))
        for method in _order(runs):
            ttitle = f"{suite}, {shots}-shot, {method}: per-task accuracy (%) after each session"
            md = task_table(runs[method], ttitle)
            markdown.append(md)
            for ext, text in (("md", md), ("tex", task_table(runs[method], ttitle, latex=True))):
                written.append(out / f"tasks_{tag}_{method}.{ext}")
                written[-1].write_text(text)
            written.append(plot_heatmap(runs[method], out / f"heatmap_{tag}_{method}.png", ttitle))
            graphs = [r for r in runs[method] if (r.get("extras") or {}).get("prompt_similarity")]
            if graphs:  # the first seed's graph
                written.append(plot_similarity(graphs[0], out / f"similarity_{tag}_{method}.png",
                                               f"{method} prompt similarity\n{suite} {shots}-shot, "
                                               f"seed {graphs[0]['seed']}"))
    written.append(out / "report.md")
    written[-1].write_text("\n".join(markdown))
    written.append(out / "summary.json")
    written[-1].write_text(json.dumps(summaries, indent=1, default=str))
    return written


def _config_value(result: dict, key: str):
    value = result.get("config") or {}
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def _sortable(value):
    return (0, value, "") if isinstance(value, (int, float)) else (1, 0, str(value))


def ablation_table(results: list[dict], key: str, title: str) -> str:
    """Average Acc. (percent, mean ± std over seeds) per method and value of config ``key``."""
    shots = sorted({r["shots"] for r in results})
    groups = sorted({(r["method"], _config_value(r, key)) for r in results},
                    key=lambda g: (METHOD_ORDER.index(g[0]) if g[0] in METHOD_ORDER else 99,
                                   _sortable(g[1])))
    header = ["method", key, *[f"{k}-shot Average Acc." for k in shots]]
    rows = []
    for method, v in groups:
        cells = []
        for k in shots:
            accs = [r["metrics"]["average_acc"] for r in results
                    if r["shots"] == k and r["method"] == method and _config_value(r, key) == v]
            cells.append(_pm(_mean_std(accs)) + (f" (n={len(accs)})" if accs else ""))
        rows.append([method, str(v), *cells])
    return _render(header, rows, title, latex=False)


class AblationReportCallback(Callback):
    """Hydra callback: the ablation table (Average Acc. per value of ``key``) after a multirun."""

    def __init__(self, root: str, key: str, title: str = ""):
        super().__init__()
        self.root, self.key, self.title = root, key, title or f"Ablation over {key}"

    def on_multirun_end(self, config, **kwargs) -> None:
        results = load_results(self.root)
        if not results:
            raise FileNotFoundError(f"{self.root}: no complete results.json found")
        table = ablation_table(results, self.key, self.title)
        out = Path(self.root) / "report"
        out.mkdir(parents=True, exist_ok=True)
        (out / "ablation.md").write_text(table)
        paths = [out / "ablation.md"]
        for r in results:  # the prompt-similarity heatmap of each run that has a graph
            if (r.get("extras") or {}).get("prompt_similarity"):
                name = f"similarity_{r['shots']}shot_{self.key.split('.')[-1]}={_config_value(r, self.key)}_seed{r['seed']}.png"
                paths.append(plot_similarity(r, out / name, f"{r['suite']} {r['shots']}-shot, "
                                             f"{self.key}={_config_value(r, self.key)}"))
        print(table)
        print("report files:\n" + "\n".join(f"  {p}" for p in paths))


class GridReportCallback(Callback):
    """Hydra callback: write the comparison report when a multirun ends.

    Configure in a recipe's config::

        hydra:
          callbacks:
            report:
              _target_: topic_rl.fsail.report.GridReportCallback
              root: outputs/fsail/${suite}
    """

    def __init__(self, root: str, baseline: str = "finetune"):
        super().__init__()
        self.root, self.baseline = root, baseline

    def on_multirun_end(self, config, **kwargs) -> None:
        paths = write_report(self.root, baseline=self.baseline)
        for path in paths:
            if path.name.startswith("sessions_") and path.suffix == ".md":
                print(path.read_text())
        out = Path(self.root) / "report"
        print(f"report: {out / 'report.md'} (every table), {len(paths)} files in {out}: "
              "sessions_* (Tables 1-2), tasks_* (Tables 10-11), curves_*/heatmap_*/similarity_* (PNG)")


def main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Write the comparison report of every complete "
                                     "results.json under a folder (into <root>/report).")
    parser.add_argument("root")
    parser.add_argument("--baseline", default="finetune", help="the method Final Improv. is measured against")
    args = parser.parse_args(argv)
    paths = write_report(args.root, baseline=args.baseline)
    print(f"{len(paths)} files in {Path(args.root) / 'report'}; every table: {Path(args.root) / 'report' / 'report.md'}")


if __name__ == "__main__":
    main()
