"""Global planner: a whole start-to-goal path with per-point sigma (CNP, FFNN, straight line)."""

PLANNERS = ("cnp", "cnp-plain", "ffnn", "straight")
"""Global planner names (defined here, without torch, so CLIs can list them cheaply)."""
