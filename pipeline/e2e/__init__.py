"""The end-to-end benchmark (issue #9): processed demos, simulated trials, scoring and baselines."""
