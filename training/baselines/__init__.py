"""Baselines and MORL peers, each behind the same train-then-deploy interface (training.algorithms)."""
