"""Per-episode processing stages: tactile-anchored alignment, quality gate, denoising, rig calibration."""
