"""Offline evaluation of global planners on a scenario suite, and the paper-style comparison figure.

A scene's path is collision-free when the robot disc swept along it (exactly, segment by segment)
stays off every obstacle disc and inside the room. A scene is *ambiguous* when an obstacle's
centre is within 0.1 m of the start-goal segment (either way round is equally good), and
*blocking* when an obstacle's disc is within the robot radius of it (the straight line collides).
A scene is *repaired* when the planner's chosen path is a geometric repair of its model's
(``CNPPlanner.repairs`` grew during the plan; planners without that count never repair).
"""

from __future__ import annotations

import time

import numpy as np

from services.global_planner import core
from shared import polyline, scenarios
from shared.outcomes import Outcome

AMBIGUOUS_OFFSET = 0.1


def scene_arrays(scenario: scenarios.Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """start (2,), goal (2,), obstacles (N, 5) as at t = 0, room (4,)."""
    obstacles = np.array([(*o.center, o.radius, *o.velocity) for o in scenario.obstacles], float).reshape(-1, 5)
    room = scenario.room
    return (np.array(scenario.robot.start, float), np.array(scenario.robot.goal, float), obstacles,
            np.array([room.x_min, room.x_max, room.y_min, room.y_max]))


def classify(start, goal, obstacles) -> dict:
    """The scene's line offsets: nearest obstacle centre to the line, and ambiguous/blocking flags."""
    if not len(obstacles):
        return {"line_offset": None, "ambiguous": False, "blocking": False}
    offset = core.segment_distance(start[None], goal[None], obstacles[:, :2])[0]
    return {"line_offset": float(offset.min()),
            "ambiguous": bool((offset < AMBIGUOUS_OFFSET).any()),
            "blocking": bool((offset < obstacles[:, 2] + core.ROBOT_RADIUS).any())}


def evaluate_scene(planner, scenario: scenarios.Scenario) -> dict:
    start, goal, obstacles, room = scene_arrays(scenario)
    repairs = getattr(planner, "repairs", 0)
    began = time.perf_counter()
    points, sigmas = planner.plan(start, goal, obstacles, room)
    elapsed = time.perf_counter() - began
    repaired = getattr(planner, "repairs", 0) > repairs
    gap = core.clearance(points, obstacles, room)
    return {"scenario": scenario.name, "planner": planner.name, "collision_free": gap > 0.0,
            "clearance": round(gap, 4), "endpoint_error": round(float(np.linalg.norm(points[-1] - goal)), 4),
            "path_length": round(polyline.length(points), 3),
            "mean_sigma": round(float(np.linalg.norm(sigmas, axis=-1).mean()), 4),
            "plan_ms": round(1000 * elapsed, 3), "repaired": repaired, **classify(start, goal, obstacles)}


def _rate(rows: list[dict]) -> float | None:
    return round(float(np.mean([r["collision_free"] for r in rows])), 4) if rows else None


def summarize(rows: list[dict]) -> dict:
    """The summary entry for one planner, plus the blocking-only and remaining splits."""
    ambiguous = [r for r in rows if r["ambiguous"]]
    blocking = [r for r in rows if r["blocking"]]
    return {"scenes": len(rows), "collision_free_rate": _rate(rows),
            "collision_free_rate_ambiguous": _rate(ambiguous),
            "collision_free_rate_blocking": _rate(blocking),
            "collision_free_rate_not_ambiguous": _rate([r for r in rows if not r["ambiguous"]]),
            "ambiguous_scenes": len(ambiguous), "blocking_scenes": len(blocking),
            "endpoint_error_median": round(float(np.median([r["endpoint_error"] for r in rows])), 4),
            "clearance_median": round(float(np.median([r["clearance"] for r in rows])), 4),
            "plan_ms_median": round(float(np.median([r["plan_ms"] for r in rows])), 3),
            "repaired_rate": round(float(np.mean([r.get("repaired", False) for r in rows])), 4)}


def evaluate(suite: list[scenarios.Scenario], planners: dict, progress: bool = True) -> dict:
    """``{"scenes": [...], "summary": {name: {...}}}`` for every planner on every scenario."""
    from tqdm import tqdm

    rows = []
    with tqdm(total=len(suite) * len(planners), desc="scenes", unit="scene", disable=not progress) as bar:
        for name, planner in planners.items():
            for scenario in suite:
                rows.append({**evaluate_scene(planner, scenario), "planner": name})
                bar.update(1)
    return {"scenes": rows,
            "summary": {name: summarize([r for r in rows if r["planner"] == name]) for name in planners}}


def figure_scenes(suite: list[scenarios.Scenario], count: int) -> list[scenarios.Scenario]:
    """The scenes the figure shows: the blocking ones nearest the line first (the paper's point)."""
    ranked = sorted(suite, key=lambda s: (not classify(*scene_arrays(s)[:3])["blocking"],
                                          classify(*scene_arrays(s)[:3])["line_offset"] or 0.0))
    return ranked[:count]


def expert_path(scenario: scenarios.Scenario) -> np.ndarray | None:
    """The SFM expert's driven path in the simulator (as in the demonstrations)."""
    from services.learning.collect import demonstrate

    demo = demonstrate(scenario)
    return demo.robot[:, :2] if demo.outcome[0] == Outcome.SUCCESS else None


STYLES = {"expert": ("black", "-", "SFM expert"), "cnp": ("tab:blue", "-", "CNP + mode selection"),
          "cnp-plain": ("tab:cyan", "--", "CNP (start+goal)"), "ffnn": ("tab:red", "-", "FFNN"),
          "straight": ("grey", ":", "straight")}


def plot_comparison(suite: list[scenarios.Scenario], planners: dict, out_png, columns: int = 4,
                    rows: int = 2, expert: bool = True) -> None:
    """A grid of scenes with the expert's and each planner's path (sigma as a band for the CNP)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    chosen = figure_scenes(suite, columns * rows)
    fig, axes = plt.subplots(rows, columns, figsize=(2.3 * columns, 3.9 * rows), squeeze=False)
    for ax, scenario in zip(axes.ravel(), chosen):
        start, goal, obstacles, room = scene_arrays(scenario)
        for x, y, r, *_ in obstacles:
            ax.add_patch(Circle((x, y), r, color="0.55"))
            ax.add_patch(Circle((x, y), r + core.ROBOT_RADIUS, fill=False, ls=":", color="0.55", lw=0.8))
        paths = {"expert": expert_path(scenario) if expert else None}
        for name, planner in planners.items():
            paths[name] = planner.plan(start, goal, obstacles, room)
        for name, value in paths.items():
            if value is None:
                continue
            colour, style, label = STYLES.get(name, ("tab:green", "-", name))
            points = value if name == "expert" else value[0]
            ax.plot(points[:, 0], points[:, 1], style, color=colour, lw=1.4, label=label)
            if name == "cnp":
                sigma = np.linalg.norm(value[1], axis=-1)
                ax.fill_betweenx(points[:, 1], points[:, 0] - 2 * sigma, points[:, 0] + 2 * sigma,
                                 color=colour, alpha=0.15, lw=0)
        ax.plot(*start, "go", ms=5)
        ax.plot(*goal, "r*", ms=8)
        ax.set_xlim(room[0], room[1])
        ax.set_ylim(room[2], room[3])
        ax.set_aspect("equal")
        ax.set_title(scenario.name, fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[len(chosen):]:
        ax.axis("off")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
