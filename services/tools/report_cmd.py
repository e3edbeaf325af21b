"""``socnav report RESULTS.json... --out DIR``: compare planners across ``socnav evaluate`` results.

Writes ``DIR/report.md`` (a Markdown table, units in the header, intervals as ``0.95 [0.91, 0.97]``),
``DIR/report.csv`` (one row per planner, separate low/high columns) and PNG plots: outcomes with
Wilson intervals, time-to-goal and path-length distributions, minimum distances to people and
obstacles with minimum time-to-collision, personal-space time, and who drove. The figures come
from :mod:`shared.report` (which also says how files are merged and how the expert gap is paired).
Bad input exits non-zero with a message naming the file and the field.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

from shared import report
from shared.cli import command_parser, output_dir
from shared.outcomes import Outcome

COLUMNS = (
    *((f"{outcome.value}_rate", outcome.value) for outcome in Outcome),  # as shared.report.planner_row keys them
    ("time_to_goal", "time to goal (s)"),
    ("path_length", "path length (m)"),
    ("spl", "SPL"),
    ("min_pedestrian_distance", "min dist. people (m)"),
    ("mean_pedestrian_distance", "mean dist. people (m)"),
    ("min_obstacle_distance", "min dist. obstacles (m)"),
    ("personal_space_time", "personal-space time (s)"),
    ("min_time_to_collision", "min TTC (s)"),
    ("jerk", "jerk (m/s³)"),
)
"""(row key, Markdown header) of every estimate column, in table order."""
HUMAN_COLUMNS = (
    ("robot_collision_rate", "collisions, the robot's"),
    ("pedestrian_collision_rate", "collisions, a person's"),
    ("displacement_mean", "displacement from the person (m)"),
    ("displacement_final", "final displacement (m)"),
    ("human_path_ratio", "path / the person's"),
    ("human_time_ratio", "time / the person's"),
)
"""The columns added where the episodes took a real person's place (shared.report.HUMAN_METRICS)."""


def columns_of(rows: list[dict[str, Any]]) -> tuple[tuple[str, str], ...]:
    return COLUMNS + HUMAN_COLUMNS if any("displacement_mean" in row for row in rows) else COLUMNS
PLOTS = ("outcomes.png", "time_and_path.png", "distances.png", "personal_space.png", "drivers.png")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("results", nargs="+", help="results JSON files written by socnav evaluate")
    parser.add_argument("--out", required=True, help="directory for report.md, report.csv and the plots")
    return parser


def _fmt(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _cell(estimate: report.Estimate, digits: int = 2) -> str:
    if estimate.value is None:
        return "–"
    if estimate.low is None:
        return _fmt(estimate.value, digits)
    return f"{estimate.value:.{digits}f} [{estimate.low:.{digits}f}, {estimate.high:.{digits}f}]"


def markdown(rows: list[dict[str, Any]]) -> str:
    """The comparison table in Markdown, with a line on how to read it."""
    with_gap = any(row["gap"] is not None for row in rows)
    columns = columns_of(rows)
    header = ["planner", "episodes", *(title for _, title in columns), "expert share of ticks"]
    if with_gap:
        header += [f"Δ success vs {report.EXPERT}", f"Δ time to goal vs {report.EXPERT} (s)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row["planner"], str(row["episodes"]), *(_cell(row[key]) for key, _ in columns),
                 _fmt(row["expert_share"])]
        if with_gap:
            gap = row["gap"]
            if gap is None:
                cells += ["–", "–"]
            else:
                difference = gap["success_rate_difference"]
                cells += [f"{difference:+.2f} ({gap['paired_scenes']} scenes)" if difference is not None else "–",
                          f"{_cell(gap['time_difference'])} ({gap['time_difference'].n} scenes)"]
        lines.append("| " + " | ".join(cells) + " |")
    notes = ("Rates: fraction of episodes [95 % Wilson interval]. Means [95 % bootstrap interval]: time to goal and "
             "path length over successes, distances (edge to edge) over episodes with people or obstacles, "
             "min TTC (constant velocity) over episodes ever on a collision course. Expert share: ticks the "
             f"fallback expert drove. Δ vs {report.EXPERT}: paired on the scenes both ran; time over scenes "
             "both succeeded.")
    if columns is not COLUMNS:
        notes += (" In a real person's place: a collision is the robot's unless it stood or backed away; "
                  "displacement (mean, final) from the person at the same time; path and time (successes) "
                  "over the person's.")
    return "\n".join(lines) + "\n\n" + notes + "\n"


def csv_rows(rows: list[dict[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    """Columns and one flat dict per planner: value, _low, _high (and _n for means) per estimate."""
    columns = ["planner", "episodes"]
    estimates = columns_of(rows)
    for key, _ in estimates:
        columns += [key, f"{key}_low", f"{key}_high", f"{key}_n"]
    columns += ["expert_share", "drivers", "paired_scenes", "success_rate_difference", "time_difference",
                "time_difference_low", "time_difference_high", "time_difference_n"]
    flat = []
    for row in rows:
        out: dict[str, Any] = {"planner": row["planner"], "episodes": row["episodes"],
                               "expert_share": row["expert_share"], "drivers": json.dumps(row["drivers"])}
        for key, _ in estimates:
            estimate = row[key]
            out.update({key: estimate.value, f"{key}_low": estimate.low, f"{key}_high": estimate.high,
                        f"{key}_n": estimate.n})
        gap = row["gap"]
        if gap is not None:
            time = gap["time_difference"]
            out.update({"paired_scenes": gap["paired_scenes"], "success_rate_difference": gap["success_rate_difference"],
                        "time_difference": time.value, "time_difference_low": time.low,
                        "time_difference_high": time.high, "time_difference_n": time.n})
        flat.append({c: ("" if out.get(c) is None else out[c]) for c in columns})
    return columns, flat


def _values(episodes: list[dict], field: str, successes_only: bool = False) -> list[float]:
    return [float(e[field]) for e in episodes if e.get(field) is not None
            and (not successes_only or Outcome(e["outcome"]) is Outcome.SUCCESS)]


def _boxes(ax, data: dict[str, list[float]], ylabel: str, title: str) -> None:
    names = list(data)
    filled = [values if values else [float("nan")] for values in data.values()]
    ax.boxplot(filled, showmeans=True)
    ax.set_xticks(range(1, len(names) + 1), [f"{n}\n(n={len(data[n])})" for n in names], fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if not any(data.values()):
        ax.text(0.5, 0.5, "none in these episodes", transform=ax.transAxes, ha="center", va="center")


def plot(rows: list[dict[str, Any]], episodes: dict[str, list[dict]], out_dir: Path) -> list[Path]:
    """Write the PNG plots into ``out_dir``; their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [row["planner"] for row in rows]
    paths = [out_dir / name for name in PLOTS]
    width = max(4.0, 1.4 * len(names))

    fig, ax = plt.subplots(figsize=(width + 2.0, 3.8))
    bar = 0.26
    for i, (kind, colour) in enumerate(((Outcome.SUCCESS, "tab:green"), (Outcome.COLLISION, "tab:red"),
                                        (Outcome.TIMEOUT, "tab:orange"))):
        estimates = [row[f"{kind.value}_rate"] for row in rows]
        values = [e.value or 0.0 for e in estimates]
        errors = [[v - (e.low if e.low is not None else v) for v, e in zip(values, estimates)],
                  [(e.high if e.high is not None else v) - v for v, e in zip(values, estimates)]]
        ax.bar([j + (i - 1) * bar for j in range(len(names))], values, bar, yerr=errors, capsize=3,
               color=colour, label=kind.value)
    ax.set_xticks(range(len(names)), [f"{row['planner']}\n(n={row['episodes']})" for row in rows], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("fraction of episodes")
    ax.set_title("outcomes (95 % Wilson intervals)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    panels = (
        (paths[1], (("time", True, "time to goal (s)", "successful episodes"),
                    ("path_length", True, "path length (m)", "successful episodes"))),
        (paths[2], (("min_pedestrian_distance", False, "min distance to people (m)", "edge to edge"),
                    ("min_obstacle_distance", False, "min distance to obstacles (m)", "edge to edge"),
                    ("min_time_to_collision", False, "min time-to-collision (s)", "constant velocity"))),
        (paths[3], (("personal_space_time", False, "time within 0.5 m of a person (s)", "personal space"),)),
    )
    for path, specs in panels:
        fig, axes = plt.subplots(1, len(specs), figsize=(width * len(specs), 3.8), squeeze=False)
        for ax, (field, successes_only, ylabel, title) in zip(axes[0], specs):
            _boxes(ax, {n: _values(episodes[n], field, successes_only) for n in names}, ylabel, title)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(width + 2.0, 3.8))
    sources = sorted({s for row in rows for s in row["drivers"]})
    bottoms = [0.0] * len(rows)
    colours = plt.get_cmap("tab10")
    for i, source in enumerate(sources):
        shares = [row["drivers"].get(source, 0) / max(1, sum(row["drivers"].values())) for row in rows]
        ax.bar(range(len(rows)), shares, bottom=bottoms, color=colours(i % 10), label=source)
        bottoms = [b + s for b, s in zip(bottoms, shares)]
    undeclared = [1.0 if not row["drivers"] else 0.0 for row in rows]
    if any(undeclared):
        ax.bar(range(len(rows)), undeclared, color="lightgray", label="the planner itself (no sources)")
    ax.set_xticks(range(len(rows)), names, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share of ticks")
    ax.set_title("who drove")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(paths[4], dpi=110)
    plt.close(fig)
    return paths


def write_report(paths: list[str | Path], out_dir: Path) -> list[Path]:
    """Compute the comparison and write report.md, report.csv and the plots; the written paths."""
    by_planner = report.gather(paths)
    rows = report.compare(by_planner)
    episodes = {name: list(scenes.values()) for name, scenes in by_planner.items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.md").write_text(markdown(rows), encoding="utf-8")
    columns, flat = csv_rows(rows)
    with open(out_dir / "report.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(flat)
    return [out_dir / "report.md", out_dir / "report.csv", *plot(rows, episodes, out_dir)]


def run(args: argparse.Namespace) -> int:
    written = write_report(args.results, output_dir(args.out, "--out"))
    print(f"wrote {', '.join(str(p) for p in written)}")
    return 0
