"""Training stages: visual-anchor self-supervision, stage-1 visuo-tactile pretraining (and ACT, stage 2)."""
