"""Closed-loop evaluation of policies on the simulated robot: rollouts, the evaluator
(held-out seeds, Wilson intervals, per-trial records), the paper's evaluation figures and
the Table I reproduction."""
