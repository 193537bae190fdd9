"""Training: stage 1 (touch-encoder pretraining) and stage 2 (the ACT policy)."""
