"""Touch necessity on a few seeds: with touch the scripted demonstrator succeeds, blind
(touch replaced by the prediction of its model; see ``Task.sense``) it fails, on the tasks
where the paper's story says touch is what makes the difference; and the invisible hidden
quantities do not show in the pre-contact camera view. The full figures are in
tests/benchmarks/test_bench_touch_necessity.py."""
import json

import numpy as np
import pytest

from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.sim.tasks.base import CAMERA_POSITION_ERROR_M, CAMERA_SIZE_ERROR_M
from dexvitac_lib.sim.tasks.necessity import demo_episode, pixel_change

NEEDS_TOUCH = {"pipetting": 10, "erasing": 0, "fruit": 0, "insertion": 0}
"""task -> a seed on which the touch demonstrator succeeds and the blind one fails."""


def test_blind_task_has_the_same_scene_and_its_own_camera_errors():
    for name, cls in TASKS.items():
        a, b = cls(np.random.default_rng(7)), cls(np.random.default_rng(7), blind=True)
        assert json.dumps(a.scene()) == json.dumps(b.scene())  # blind changes the demonstrator, not the world
        assert b.blind and not a.blind
        assert a.vision_rng.normal() == b.vision_rng.normal()  # camera errors: their own seeded draws
    # the stated camera errors at the 96 px policy resolution: a few millimetres
    assert 0.003 < CAMERA_POSITION_ERROR_M < 0.01 and 0.001 < CAMERA_SIZE_ERROR_M < 0.005


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(NEEDS_TOUCH))
def test_touch_succeeds_where_blind_fails(name):
    seed = NEEDS_TOUCH[name]
    felt = demo_episode(name, seed)
    assert felt.success, felt.reason
    blind = demo_episode(name, seed, blind=True)
    assert not blind.success, blind.reason


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pipetting", "fruit", "insertion"])
def test_invisible_quantities_do_not_show_before_contact(name):
    changed, total = pixel_change(name, 0, size=96)
    assert changed < 0.001 * total
