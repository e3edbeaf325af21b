"""Local planner service: planners that turn the world view into a velocity command."""
