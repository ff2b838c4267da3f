"""Evaluation: simulator rollouts (truth) and off-policy estimates."""
