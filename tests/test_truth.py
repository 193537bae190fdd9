"""The ground-truth sidecars: tactile forces kept to the sensor's 0.01 N resolution."""
from __future__ import annotations

import numpy as np
import pytest

from dexvitac_lib.io import truth
from dexvitac_lib.errors import RecordingError


def test_tactile_truth_round_trip_to_a_hundredth_of_a_newton(tmp_path):
    rng = np.random.default_rng(0)
    force = np.where(rng.random((7, 5, 8, 16)) < 0.3, rng.uniform(0, 25, (7, 5, 8, 16)), 0).astype(np.float32)
    force[0, 0, 0, 0] = 0.004  # below half a hundredth: stored as 0
    contact = force.sum(axis=(2, 3)) > 0
    truth.write_tactile_truth(tmp_path, force, contact)
    back = truth.read_tactile_truth(tmp_path)
    assert back["force"].dtype == np.float32 and back["force"].shape == force.shape
    assert np.abs(back["force"] - force).max() <= 0.005 + 1e-6
    assert back["force"][0, 0, 0, 0] == 0.0
    assert (back["contact"] == contact).all()


def test_tactile_truth_names_a_broken_file(tmp_path):
    (tmp_path / truth.TACTILE_TRUTH_FILE).write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match="tactile_truth.npz"):
        truth.read_tactile_truth(tmp_path)
    assert truth.read_tactile_truth(tmp_path / "none") is None
