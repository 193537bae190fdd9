"""Learning models: the frozen visual anchor, the tactile/kinematic encoders (paper Eq. 5),
the contrastive pretraining loss (Eq. 6-7) and the ACT policy (Sec. III-D)."""
