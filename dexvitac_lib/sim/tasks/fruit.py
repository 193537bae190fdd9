"""Fruit collection: pick look-alike fruits into a basket without crushing or dropping any.

Scene: ``n_fruits`` spheres of the same size and colour in a row on the table, an open
basket beside them. Hidden per fruit: mass, surface stiffness (PyBullet contact
stiffness: a soft fruit gives under the fingers) and crush threshold (softer fruit
bruises at a lower force, as ripe fruit does).

Each step the total contact normal force that bodies other than the table, the basket
and the fruits put on each fruit is low-passed; above the fruit's threshold it is
crushed. A fruit that has been lifted and then touches the table again was dropped.
Success = at the end every fruit lies in the basket, none crushed, none dropped.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pybullet as p

from dexvitac_lib.bodies.human_hand import HandParams
from dexvitac_lib.sim.tasks.base import (CAMERA_SIZE_ERROR_M, TABLE_TOP_Z, GraspModel, HandCommand, LowPass, PinchFamily, PinchPose, Squeeze, Task, Tremor, make_compound, phase_at, pinch_prediction, series)

FRUIT_RADIUS_M = 0.028
BASKET_HALF_M = 0.07
BASKET_WALL_M = 0.045
LIFT_M = 0.02  # higher than this above its resting height = lifted
STIFFNESS_RANGE_N_M = (1000.0, 4000.0)  # firm (0) ... ripe (1), see Fruit.__init__


class Fruit(Task):
    """Collect every fruit into the basket, none crushed or dropped."""

    name = "fruit"
    default_duration_s = 19.8  # paper, Fig. 7
    scene_attributes = ("fruit_xy", "basket_xy")
    # look-alike fruits: nothing of this shows; (low, high) over all fruits
    invisible = {"mass_kg": (0.05, 0.16), "stiffness_n_m": STIFFNESS_RANGE_N_M, "crush_n": (3.5, 9.5)}

    def __init__(self, rng: np.random.Generator, *, n_fruits: int = 3, **kw: Any):
        super().__init__(rng, **kw)
        if not 1 <= n_fruits <= 4:
            from dexvitac_lib.errors import ConfigError

            raise ConfigError(f"fruit: n_fruits must be 1-4, got {n_fruits}")
        self.n = n_fruits
        soft = rng.uniform(0.0, 1.0, n_fruits)  # 0 = firm ... 1 = ripe
        self.hidden = {
            "mass_kg": [float(m) for m in rng.uniform(*self.invisible["mass_kg"], n_fruits)],
            "stiffness_n_m": [float(STIFFNESS_RANGE_N_M[1] - np.ptp(STIFFNESS_RANGE_N_M) * s) for s in soft],
            "crush_n": [float(9.0 - 5.0 * s + e) for s, e in zip(soft, rng.uniform(-0.5, 0.5, n_fruits))],
        }
        xs = np.linspace(0.25, 0.25 + 0.085 * (n_fruits - 1), n_fruits)
        self.fruit_xy = np.stack([xs + rng.uniform(-0.008, 0.008, n_fruits),
                                  0.08 + rng.uniform(-0.012, 0.012, n_fruits)], axis=1)
        self.basket_xy = np.array([0.31, -0.11])
        self.crushed = np.zeros(n_fruits, bool)
        self.dropped = np.zeros(n_fruits, bool)
        self.lifted = np.zeros(n_fruits, bool)
        self.peak_n = np.zeros(n_fruits)
        self.grasps: list[GraspModel] = []
        self.final_in_basket = np.zeros(n_fruits, bool)
        self._filters = [LowPass() for _ in range(n_fruits)]

    def scene_options(self) -> dict[str, Any]:
        return {"n_fruits": self.n}

    def build_scene(self, client: int) -> None:
        a, w, hgt = BASKET_HALF_M, 0.005, BASKET_WALL_M
        boxes = [((a + w, a + w, w / 2), (0, 0, w / 2)),
                 ((w / 2, a + w, hgt / 2), (a + w / 2, 0, hgt / 2)), ((w / 2, a + w, hgt / 2), (-a - w / 2, 0, hgt / 2)),
                 ((a, w / 2, hgt / 2), (0, a + w / 2, hgt / 2)), ((a, w / 2, hgt / 2), (0, -a - w / 2, hgt / 2))]
        self.basket = make_compound(client, boxes, (self.basket_xy[0], self.basket_xy[1], TABLE_TOP_Z),
                                    rgba=(0.6, 0.45, 0.2, 1))
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=FRUIT_RADIUS_M, physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=FRUIT_RADIUS_M, rgbaColor=[0.85, 0.35, 0.1, 1],
                                  physicsClientId=client)
        self.fruits = []
        h = self.hidden
        for i, (x, y) in enumerate(self.fruit_xy):
            b = p.createMultiBody(h["mass_kg"][i], col, vis, [x, y, TABLE_TOP_Z + FRUIT_RADIUS_M], physicsClientId=client)
            k = h["stiffness_n_m"][i]
            m = h["mass_kg"][i]
            p.changeDynamics(b, -1, lateralFriction=1.0, rollingFriction=0.01, spinningFriction=0.01,  # not a perfect ball
                            
                             contactStiffness=k, contactDamping=2.0 * np.sqrt(k * m), physicsClientId=client)
            self.fruits.append(b)
        self.rest_z = TABLE_TOP_Z + FRUIT_RADIUS_M
        self._static = {self.table, self.basket, *self.fruits}
        dt = float(p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
        self._filters = [LowPass(dt_s=dt) for _ in range(self.n)]

    def set_gripper(self, body: int) -> None:
        """Give the fruits a friction-limited grasp model against ``body`` (the hand)."""
        self.grasps = [GraspModel(self.client, f, body) for f in self.fruits]

    # ------------------------------------------------------------------ check
    def on_step(self, client: int, t_s: float) -> None:
        for i, fb in enumerate(self.fruits):
            pts = p.getContactPoints(bodyA=fb, physicsClientId=client)
            squeeze = 0.0
            on_table = False
            for c in pts:
                if c[2] == self.table:
                    on_table = on_table or c[9] > 0.0  # manifold points may be a hair apart
                elif c[2] not in self._static:
                    squeeze += c[9]
            f = self._filters[i](squeeze)
            self.peak_n[i] = max(self.peak_n[i], f)
            if f > self.hidden["crush_n"][i] and not self.crushed[i]:
                self.crushed[i] = True
                p.changeVisualShape(fb, -1, rgbaColor=[0.35, 0.2, 0.1, 1], physicsClientId=client)
            if self.grasps:
                g = self.grasps[i]
                g.update([c for c in pts if c[2] == g.gripper])
            if not self.lifted[i]:
                z = p.getBasePositionAndOrientation(fb, physicsClientId=client)[0][2]
                self.lifted[i] = z > self.rest_z + LIFT_M
            elif on_table:
                self.dropped[i] = True

    def in_basket(self) -> np.ndarray:
        """(n,) bool: each fruit inside the basket's walls."""
        out = np.zeros(self.n, bool)
        for i, fb in enumerate(self.fruits):
            pos = np.asarray(p.getBasePositionAndOrientation(fb, physicsClientId=self.client)[0])
            # inside the walls and below the rim (a fruit lying on another one counts)
            out[i] = bool(np.all(np.abs(pos[:2] - self.basket_xy) < BASKET_HALF_M)
                          and pos[2] < TABLE_TOP_Z + BASKET_WALL_M + FRUIT_RADIUS_M)
        return out

    def outcome(self) -> tuple[bool, str]:
        inside = self.final_in_basket = self.in_basket()
        crush = self.hidden["crush_n"]
        if self.crushed.any():
            i = int(np.argmax(self.crushed))
            return False, f"fruit {i} crushed ({self.peak_n[i]:.2f} N > {crush[i]:.2f} N)"
        if self.dropped.any():
            return False, f"fruit {int(np.argmax(self.dropped))} dropped"
        if not inside.all():
            return False, f"{int(inside.sum())} of {self.n} fruits in the basket"
        return True, f"all {self.n} fruits collected (peak forces {np.round(self.peak_n, 2).tolist()} N)"

    # ------------------------------------------------------------------ demonstrator
    def plan(self, hand) -> None:
        """The person: for each fruit in turn, reach above it, come down around it, close
        thumb and index until touch is felt and grip to a gentle remembered force, lift,
        carry it over the basket, lower it and open."""
        rng, op = self.rng, self.operator
        self.set_gripper(hand.body)
        self._pose = PinchPose(PinchFamily.for_hand(hand, ("index",), (0.03, 0.04, 0.05, 0.06, 0.07, 0.08), narrow=True))
        self._axis = np.array([0.0, -1.0, 0.0])
        self._forward = np.array([0.25, 0.0, -1.0])
        self._tremor = Tremor(rng, op.tremor_m)
        self._per = self.duration_s / self.n
        self._grip_n = [1.6 * op.force_scale * (1.0 + rng.normal(0.0, op.force_noise)) for _ in range(self.n)]
        self._aims = [np.r_[xy, self.rest_z] + rng.normal(0.0, op.aim_error_m, 3) * [1, 1, 0.3] for xy in self.fruit_xy]
        # each fruit to its own spot in the basket (a person does not stack them), the far
        # side (+x, away from the palm) first so the hand does not bump fruit already in
        spots = np.array([[0.033, -0.033], [0.033, 0.033], [-0.033, -0.033], [-0.033, 0.033]])[:self.n]
        self._drops = [np.r_[self.basket_xy + sp + rng.uniform(-0.008, 0.008, 2), TABLE_TOP_Z + 0.085] for sp in spots]
        s_open = min(2 * FRUIT_RADIUS_M + 0.012 * (1 + op.aperture) + 0.004, 0.075)
        # close fast enough to be holding it well within the grip phase (0.2 of a fruit's time)
        close = max(0.02 * op.speed, (s_open - 2 * FRUIT_RADIUS_M) / (0.08 * self._per))
        self._squeezes = [Squeeze(s_open, close_speed_m_s=close, gain_m_per_n_s=0.004) for _ in range(self.n)]
        # blind: the fruit's width as the camera shows it, the flesh at its mean stiffness
        # in series with the pad (a sphere touches a flat pad at one manifold point)
        self._widths_seen = 2 * FRUIT_RADIUS_M + self.vision_rng.normal(0.0, CAMERA_SIZE_ERROR_M, self.n)
        self._k_model = series(0.5 * sum(STIFFNESS_RANGE_N_M), HandParams().pad_stiffness)
        self._home = np.array([0.2, 0.0, 0.2])
        first = self._pose.command(self._home, self._axis, self._forward, s_open)
        hand.reset(pos=first.wrist_pos, quat=first.wrist_quat, q=first.joints)
        # phases within one fruit's time, as fractions: reach, descend, grip, lift, carry, lower, open, rise
        self._phases = np.cumsum([0.0, 0.22, 0.1, 0.2, 0.1, 0.18, 0.06, 0.06, 0.08]).tolist()
        self._paths: dict[int, list[np.ndarray]] = {}

    def _path(self, i: int) -> list[np.ndarray]:
        """The waypoints of fruit ``i``'s phases (fixed by the plan; worked out once)."""
        if i not in self._paths:
            aim, drop = self._aims[i], self._drops[i]
            above, lift_to = aim + [0, 0, 0.09], aim + [0, 0, 0.1]
            prev_drop = self._drops[i - 1] + [0, 0, 0.05] if i > 0 else self._home
            self._paths[i] = [prev_drop, above, aim, aim, lift_to, drop + [0, 0, 0.03], drop, drop, drop + [0, 0, 0.06]]
        return self._paths[i]

    def _fruit_now(self, t_s: float) -> int:
        return min(int(t_s // self._per), self.n - 1)

    def predicted_touch(self, hand) -> np.ndarray:
        return pinch_prediction(hand, self._axis, self._widths_seen[self._i], self._k_model)

    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        i = self._i = self._fruit_now(t_s)
        touch = self.sense(hand, touch)
        u = (t_s - i * self._per) / self._per
        k, a = phase_at(self._phases, u)
        sq = self._squeezes[i]
        path = self._path(i)
        where = path[k] + a * (path[k + 1] - path[k])
        target = 0.0
        if k == 2:
            sq.close()
            if sq.contact_t is not None:
                target = self._grip_n[i] * min(1.0, (t_s - sq.contact_t) / 0.4)
        elif 3 <= k <= 5 and sq.state == "squeezing":
            target = self._grip_n[i]
        elif k >= 6 and sq.state == "squeezing":
            sq.open()
        s = sq.step(t_s, float(touch[0]), float(touch[1]), target)
        where = where + sq.offset * self._axis + self._tremor(t_s)
        return self._pose.command(where, self._axis, self._forward, s)
