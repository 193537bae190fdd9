"""Evaluation: representation metrics of pretrained encoders (and policy rollouts)."""
