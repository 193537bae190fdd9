"""Training: the visual anchor's self-supervision, stage 1 (touch-encoder pretraining) and stage 2 (the ACT policy)."""
