"""Reward quality: the paper's metrics, the evaluation command, reports, the outcome-leak checks, the
zero-shot baselines, store scoring, and the paired statistics of the RL tables."""
