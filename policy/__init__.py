"""Escape-maneuver residual policy: environment, training, evaluation and the policy node."""
