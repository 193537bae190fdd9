"""Shared fixtures: keep them small and generic."""
from __future__ import annotations

import pytest

from dexvitac_lib.io.streams import STREAM_NAMES, FisheyeIntrinsics

SYNTHETIC_INTRINSICS = FisheyeIntrinsics(64, 48, 15.5, 15.6, 31.7, 24.2, (0.01, -0.002, 0.0003, -0.00004))


@pytest.fixture(scope="session")
def synthetic_bag(tmp_path_factory):
    """A 3 s episode bag of every stream from seeded synthetic sources (read-only: copy it to damage it)."""
    from dexvitac_lib.testing.synthetic_source import SyntheticSource
    from dexvitac_lib.io.record import record_offline

    bag = tmp_path_factory.mktemp("synthetic") / "episode"
    record_offline([SyntheticSource(n, 3.0, seed=7) for n in STREAM_NAMES], bag, SYNTHETIC_INTRINSICS)
    return bag
