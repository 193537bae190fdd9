"""Contact-aware F_R: where the human's pads touch, the robot's pads touch.

Plain F_R (:mod:`.ik`) matches absolute pad-centre positions, scaled about the wrist.
That is the wrong objective on contact: a 1-DoF Inspire finger cannot reach an arbitrary
point, so the solver trades millimetres between fingers, the pads end up beside the
object and the load goes through bare links. Here, per frame, the pads the human has in
contact (from the denoised tactile) are aligned in the contact's own frame instead:

- a press (a pad in contact, no opposing thumb): the pad's centre *unscaled* (the object
  has its own size, not the hand's) and its normal at the human pad's normal;
- a pinch (the thumb and a finger in contact with opposing normals): in the pinch's own
  frame - its centroid, its aperture (a little inside the human's, ``squeeze_m``) and
  the two pads facing each other along their own line - not the human's absolute pad
  positions: the Inspire thumb cannot take the human thumb's pose (its pad normal never
  points distally), but a sphere or a bulb is pinched along any axis through its centre;
- the wrist may move by a small offset ``d`` (hand base frame; the arm carries it) so
  the robot's reachable pinch lands on the human's: hand and arm are solved together.

Fingers not in contact keep the plain scaled targets (in the hand frame) at a lower weight. Contact
weights ramp in ``lead_s`` before a contact starts (the robot pre-shapes) and out
``lag_s`` after it ends, so targets never jump at the onset.

Per frame, over ``x = (a, d)`` (actuators rad, wrist offset m), a weighted least-squares
cost of those terms, plus ``r(c) |d|^2`` and ``mu |x - x_prev|^2``, by projected
Levenberg-Marquardt (forward-difference Jacobian; actuator limits as bounds with an
active set, |d| clamped
to ``max_offset_m``), warm-started from the previous frame. :func:`alignment_errors`
measures the result against the human's pads.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dexvitac_lib.bodies.handmodel import HandKinematics, HandSpec
from dexvitac_lib.errors import ConfigError


@dataclass(frozen=True)
class ContactConfig:
    """Contact-aware retargeting settings.

    contact_n: pad force above which a pad is in contact, N (the denoised tactile's
        residual off contact is < 0.05 N on the sample; 0.3 N is ~10 taxels at the
        sensor's 0.03 N detection level).
    lead_s / lag_s: the contact weight ramps in this long before a contact and out this
        long after it, s (a human pre-shapes ~0.3-0.5 s before touching).
    free_weight: weight of a finger not in contact relative to one in contact.
    normal_weight: w_n, m^2 per squared unit-normal difference: 0.001 -> a 10 deg normal
        error costs as much as 5.5 mm of pad position error.
    aperture_weight: weight of a pinch's aperture error relative to a pad's position error:
        100 -> 1 mm of aperture costs as much as 10 mm of position (the aperture decides
        whether the pads touch the object at all; the force limit bounds an excess).
    offset_cost_contact / offset_cost_free: r, cost of the wrist offset per m^2 relative to
        a pad's position error, in contact (small: the arm is free to carry the pinch to
        the object) and off contact (large: the free hand follows the human's wrist).
    max_offset_m: the wrist offset is clamped to this norm, m (a retargeting error larger
        than this is not a contact alignment problem).
    smooth: mu, weight of the change from the previous frame, m^2 per rad^2 (and per m^2).
    max_iters: LM iterations per frame.
    opposition_cos: a thumb and finger pad are opposed when their normals' cosine is
        below this.
    squeeze_m: a pinch's aperture is commanded this much inside the human's, m: a
        position-servoed pinch makes grip force only by commanding past the surface, and the
        glove's aperture error is a few mm (measured, module doc); the hand's force limit
        caps what the excess squeezes.
    """

    contact_n: float = 0.3
    lead_s: float = 0.4
    lag_s: float = 0.2
    free_weight: float = 0.1
    normal_weight: float = 0.001
    aperture_weight: float = 100.0
    offset_cost_contact: float = 0.05
    offset_cost_free: float = 20.0
    max_offset_m: float = 0.06
    smooth: float = 1e-5
    max_iters: int = 15
    opposition_cos: float = -0.3
    squeeze_m: float = 0.004

    def __post_init__(self):
        if min(self.contact_n, self.lead_s, self.lag_s, self.normal_weight, self.offset_cost_contact,
               self.offset_cost_free, self.max_offset_m, self.smooth) < 0 or not 0 <= self.free_weight <= 1:
            raise ConfigError(f"ContactConfig: weights, costs and times must be >= 0 (free_weight in [0, 1]), got {self}")
        if self.max_iters < 1 or self.smooth + self.offset_cost_contact <= 0:
            raise ConfigError("ContactConfig: max_iters >= 1 and smooth + offset_cost_contact > 0 required")


@dataclass
class ContactRetargetResult:
    """Contact-aware F_R over N frames.

    actuators: (N, n_act) rad. offset_m: (N, 3) wrist offset, hand base frame (the arm
    moves the hand base by it). weight: (N, n_fingers) contact weights in [0, 1].
    held: (N,) bool, frames with non-finite targets (the previous solution held).
    """

    actuators: np.ndarray
    offset_m: np.ndarray
    weight: np.ndarray
    held: np.ndarray


def contact_weights(pad_force_n: np.ndarray, t_s: np.ndarray, config: ContactConfig = ContactConfig()) -> np.ndarray:
    """Per-frame, per-pad contact weights in [0, 1].

    Args:
        pad_force_n: (N, n_fingers) the human's pad normal force (denoised), N.
        t_s: (N,) frame times, s, increasing.
    Returns:
        (N, n_fingers): 1 while in contact (force > ``contact_n``), ramping linearly from 0
        over the ``lead_s`` before a contact and back to 0 over the ``lag_s`` after it.
    """
    f = np.nan_to_num(np.asarray(pad_force_n, float))
    t = np.asarray(t_s, float)
    if f.ndim != 2 or t.shape != (len(f),):
        raise ConfigError(f"contact_weights: pad forces (N, F) and times (N,), got {f.shape} and {t.shape}")
    on = f > config.contact_n
    w = on.astype(float)
    for j in range(f.shape[1]):
        idx = np.flatnonzero(on[:, j])
        if not idx.size:
            continue
        tc = t[idx]
        # time to the next contact frame and since the last one, for every frame
        nxt = np.searchsorted(tc, t, side="left")
        prv = nxt - 1
        ahead = np.where(nxt < len(tc), tc[np.minimum(nxt, len(tc) - 1)] - t, np.inf)
        behind = np.where(prv >= 0, t - tc[np.maximum(prv, 0)], np.inf)
        lead = np.clip(1 - ahead / max(config.lead_s, 1e-9), 0, 1) if config.lead_s > 0 else (ahead <= 0) * 1.0
        lag = np.clip(1 - behind / max(config.lag_s, 1e-9), 0, 1) if config.lag_s > 0 else (behind <= 0) * 1.0
        w[:, j] = np.maximum(w[:, j], np.maximum(lead, lag))
    return w


def pinch_members(normals: np.ndarray, weight: np.ndarray, thumb: int,
                  opposition_cos: float = ContactConfig.opposition_cos) -> list[int]:
    """The fingers opposing the thumb in one frame of the human's pose: weighted (> 0),
    with the thumb weighted, and their normals' cosine with the thumb's below
    ``opposition_cos``. normals (n_fingers, 3) unit; weight (n_fingers,)."""
    if weight[thumb] <= 0:
        return []
    return [j for j in np.flatnonzero(weight > 0) if j != thumb and normals[j] @ normals[thumb] < opposition_cos]


def alignment_errors(kin: HandKinematics, actuators: np.ndarray, offset_m: np.ndarray, tips: np.ndarray,
                     normals: np.ndarray, touching: np.ndarray, thumb: int = 0) -> dict[str, np.ndarray]:
    """How well the robot's pads sit where the human's touch, over N frames.

    Args:
        kin: the robot hand. actuators (N, n_act) rad; offset_m (N, 3) the wrist offset
            (zeros for plain F_R), hand base frame.
        tips, normals: (N, n_fingers, 3) the human's (reference) unscaled pad centres (m) and
            unit normals in the robot hand base frame.
        touching: (N, n_fingers) bool, the human's pads in contact.
    Returns:
        ``pad_mm`` / ``normal_deg``: per touching pad, robot vs human pad centre (mm) and
        normal (deg); per pinch frame (thumb + opposing finger touching, one entry per pair):
        ``aperture_mm`` (|robot aperture - human aperture|), ``centroid_mm`` (pinch
        centroid) and ``facing_deg`` (the mean angle between each robot pad's normal and the
        direction to the other pad: 0 = the pads face each other).
    """
    out = {k: [] for k in ("pad_mm", "normal_deg", "aperture_mm", "centroid_mm", "facing_deg")}
    for i in range(len(actuators)):
        if not touching[i].any() or not np.isfinite(tips[i]).all():
            continue
        rt, rn = kin.pads_and_jacobians(actuators[i])[:2]
        rt = rt + offset_m[i]
        on = np.flatnonzero(touching[i])
        out["pad_mm"] += list(1e3 * np.linalg.norm(rt[on] - tips[i, on], axis=1))
        out["normal_deg"] += list(np.degrees(np.arccos(np.clip(np.sum(rn[on] * normals[i, on], 1), -1, 1))))
        for j in pinch_members(normals[i], touching[i].astype(float), thumb):
            v = rt[j] - rt[thumb]
            u = v / max(np.linalg.norm(v), 1e-9)
            out["aperture_mm"].append(1e3 * abs(np.linalg.norm(v) - np.linalg.norm(tips[i, j] - tips[i, thumb])))
            out["centroid_mm"].append(1e3 * np.linalg.norm(0.5 * (rt[j] + rt[thumb] - tips[i, j] - tips[i, thumb])))
            face = np.degrees(np.arccos(np.clip([rn[thumb] @ u, -(rn[j] @ u)], -1, 1)))
            out["facing_deg"].append(float(face.mean()))
    return {k: np.asarray(v, float) for k, v in out.items()}


class ContactRetargeter:
    """Contact-aware F_R for one hand (module doc); keeps the previous frame for warm starts.

    Args:
        spec: the robot hand. config: settings. thumb: the name of the opposing finger.
    """

    def __init__(self, spec: HandSpec, config: ContactConfig = ContactConfig(), thumb: str = "thumb"):
        if thumb not in spec.fingers:
            raise ConfigError(f"hand {spec.name} has no finger {thumb!r} ({spec.fingers})")
        self.spec, self.config = spec, config
        self.kin = HandKinematics(spec)
        self.thumb = spec.fingers.index(thumb)
        self.lo = np.concatenate([self.kin.lower, np.full(3, -np.inf)])
        self.hi = np.concatenate([self.kin.upper, np.full(3, np.inf)])
        self._n_act = len(self.kin.lower)
        self.reset()

    def reset(self, a0: np.ndarray | None = None) -> None:
        """Forget the previous frame; start from ``a0`` (default mid-range) and no offset."""
        a = 0.5 * (self.kin.lower + self.kin.upper) if a0 is None else np.clip(a0, self.kin.lower, self.kin.upper)
        self.x_prev = np.concatenate([a, np.zeros(3)])

    def _residual(self, x, plan):
        """The weighted residual vector of one frame's cost (module doc) at ``x``."""
        cfg = self.config
        tips, nrm = self.kin.pads_and_jacobians(x[:self._n_act])[:2]
        d = x[self._n_act:]
        free, contact, normals, c, pinch, r = plan
        out = []
        th = self.thumb
        for f in range(len(tips)):
            # the plain target is the hand's own shape (hand frame: the wrist offset does not
            # move it); a contact target is where the object is (the offset moves the pad)
            out.append(np.sqrt(cfg.free_weight * (1 - c[f])) * (tips[f] - free[f]))
            if f in pinch or (f == th and pinch):
                continue  # the pinch terms below carry the contact
            out.append(np.sqrt(c[f]) * (tips[f] + d - contact[f]))
            out.append(np.sqrt(cfg.normal_weight * c[f]) * (nrm[f] - normals[f]))
        for j in pinch:
            cj = min(c[j], c[th])
            v = tips[j] - tips[th]
            L = np.linalg.norm(v)
            u = v / max(L, 1e-9)
            aperture = max(np.linalg.norm(contact[j] - contact[th]) - cfg.squeeze_m, 0.0)
            out.append(np.sqrt(cj) * (0.5 * (tips[j] + tips[th]) + d - 0.5 * (contact[j] + contact[th])))
            out.append(np.sqrt(cfg.aperture_weight * cj) * np.array([L - aperture]))
            out.append(np.sqrt(cfg.normal_weight * cj) * np.concatenate([nrm[th] - u, nrm[j] + u]))
        out.append(np.sqrt(r) * d)
        return np.concatenate(out)

    def _jacobian(self, x, plan, res):
        J = np.empty((len(res), len(x)))
        for i in range(len(x)):  # forward differences: 9 small FK evaluations
            xe = x.copy()
            xe[i] += 1e-6
            J[:, i] = (self._residual(xe, plan) - res) / 1e-6
        return J

    def _project(self, x: np.ndarray) -> np.ndarray:
        x = np.clip(x, self.lo, self.hi)
        d = x[self._n_act:]
        n = np.linalg.norm(d)
        if n > self.config.max_offset_m:
            x[self._n_act:] = d * (self.config.max_offset_m / n)
        return x

    def solve(self, free: np.ndarray, contact: np.ndarray, normals: np.ndarray, weight: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """One frame.

        Args:
            free: (n_fingers, 3) the plain (scaled) targets, m, hand base frame.
            contact: (n_fingers, 3) the human's unscaled pad centres, m, same frame.
            normals: (n_fingers, 3) the human's pad normals (unit), same frame.
            weight: (n_fingers,) contact weights in [0, 1].
        Returns:
            (actuators (n_act,) rad, wrist offset (3,) m). Becomes the next warm start.
        """
        cfg = self.config
        c = np.clip(np.asarray(weight, float), 0, 1)
        cmax = float(c.max()) if c.size else 0.0
        r = cfg.offset_cost_contact * cmax + cfg.offset_cost_free * (1 - cmax)
        plan = (free, contact, normals, c, pinch_members(normals, c, self.thumb, cfg.opposition_cos), r)
        x_prev = self.x_prev
        x = x_prev.copy()
        mu = cfg.smooth
        res = self._residual(x, plan)
        cost = res @ res
        for _ in range(cfg.max_iters):
            J = self._jacobian(x, plan, res)
            g = J.T @ res + mu * (x - x_prev)
            H = J.T @ J + (mu + 1e-6) * np.eye(len(x))
            # active set: an actuator at a limit whose descent points outwards stays there
            free_v = ~(((x <= self.lo) & (g > 0)) | ((x >= self.hi) & (g < 0)))
            step = np.zeros_like(x)
            step[free_v] = -np.linalg.solve(H[np.ix_(free_v, free_v)], g[free_v])
            for _ in range(4):  # backtracking on the projected step
                x_new = self._project(x + step)
                res_n = self._residual(x_new, plan)
                dx = x_new - x_prev
                if res_n @ res_n + mu * (dx @ dx) <= cost + mu * ((x - x_prev) @ (x - x_prev)):
                    break
                step = 0.5 * step
            else:
                break
            done = np.max(np.abs(x_new - x)) < 1e-5
            x, res, cost = x_new, res_n, res_n @ res_n
            if done:
                break
        self.x_prev = x
        return x[:self._n_act].copy(), x[self._n_act:].copy()

    def retarget(self, free: np.ndarray, contact: np.ndarray, normals: np.ndarray, weight: np.ndarray,
                 plain: np.ndarray | None = None) -> ContactRetargetResult:
        """A sequence: every argument of :meth:`solve` with a leading frame axis N. Frames with
        a non-finite target hold the previous solution (flagged). ``plain`` (N, n_act): the
        plain F_R solution, taken as it is (no offset) on frames with no contact weight at
        all (the same minimiser without contacts, solved once already)."""
        free, contact, normals = (np.asarray(v, float) for v in (free, contact, normals))
        weight = np.asarray(weight, float)
        F = len(self.spec.fingers)
        if free.ndim != 3 or free.shape[1:] != (F, 3) or contact.shape != free.shape or normals.shape != free.shape \
                or weight.shape != free.shape[:2]:
            raise ConfigError(f"hand {self.spec.name}: targets, contacts and normals must be (N, {F}, 3) and weights "
                              f"(N, {F}), got {free.shape}, {contact.shape}, {normals.shape}, {weight.shape}")
        N = len(free)
        acts, off = np.empty((N, self._n_act)), np.zeros((N, 3))
        held = ~(np.isfinite(free).all(axis=(1, 2)) & np.isfinite(contact).all(axis=(1, 2))
                 & np.isfinite(normals).all(axis=(1, 2)))
        for i in range(N):
            if held[i]:
                acts[i], off[i] = self.x_prev[:self._n_act], self.x_prev[self._n_act:]
                continue
            if plain is not None and not weight[i].any():
                acts[i] = plain[i]
                self.x_prev = np.concatenate([plain[i], np.zeros(3)])
                continue
            acts[i], off[i] = self.solve(free[i], contact[i], normals[i], weight[i])
        return ContactRetargetResult(acts, off, weight, held)
