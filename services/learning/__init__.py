"""Learning from demonstrations: collection, the training loop, global-planner evaluation."""
