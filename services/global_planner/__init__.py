"""Global planner service: a whole start-to-goal path with per-point sigma (CNP, FFNN, straight line)."""
