"""Contact-aware F_R: where the human's pads touch, the robot's pads touch.

Plain F_R (:mod:`.ik`) matches absolute pad-centre positions, scaled about the wrist.
That is the wrong objective on contact: a 1-DoF Inspire finger cannot reach an arbitrary
point, so the solver trades millimetres between fingers, the pads end up beside the
object and the load goes through bare links. Here the pads the human has in contact
(from the denoised tactile) are aligned in the contact's own frame instead:

- a press (a pad in contact, no opposing thumb): the pad's centre *unscaled* (the object
  has its own size, not the hand's) and its normal at the human pad's normal;
- a pinch (the thumb and a finger in contact with opposing normals): in the pinch's own
  frame - its centroid, its aperture (a little inside the human's, ``squeeze_m``) and
  the two pads facing each other along their own line - not the human's absolute pad
  positions: the Inspire thumb cannot take the human thumb's pose (its pad normal never
  points distally), but a sphere or a bulb is pinched along any axis through its centre;
- the wrist may move by a small offset ``d`` (hand base frame; the arm carries it) so
  the robot's reachable pinch lands on the human's: hand and arm are solved together.

The approach is part of the contact (:func:`contact_schedule`). A contact-aware retargeter
must have the robot's pads in place *before* they touch: the robot's fingers are not the
human's, so a hand that follows the human's approach with its own geometry reaches the
object with a bare link first (measured: the thumb's distal link knocks the insertion
marker over 0.2-0.8 s before the human's pads touch it). So, from ``approach_s`` before
a contact, the robot pre-shapes to that contact's pad geometry (the human's pads at the
contact's first frame, hand frame), each pad held ``open_margin_m`` back along its normal
(a pinch is that much wider on each side; not for a contact that follows the previous one
within ``approach_s``, whose pads are still aligned), and closes the margin over the last
``close_s``: the human reach-to-grasp shape in which the grip aperture opens wider than
the object early in the reach and closes onto it over its last third (Jeannerod 1984;
Smeets & Brenner 1999). After a contact the alignment blends out over ``blend_s``.

Fingers not aligned keep the plain scaled targets (in the hand frame) at a lower weight.
Per frame, over ``x = (a, d)`` (actuators rad, wrist offset m), a weighted least-squares
cost of those terms, plus ``r(c) |d|^2`` and ``mu |x - x_ref|^2`` (``x_ref``: plain F_R
plus the previous frame's alignment), by projected Levenberg-Marquardt (forward-difference
Jacobian; actuator limits as bounds with an active set, |d| clamped to ``max_offset_m``).

Continuity (the alignment changes the plain motion by bounded steps per frame):

- weights are C1 (smoothstep) ramps, pinch terms blend with the per-pad terms (no switch);
- the offset cost ``r`` is interpolated log-linearly between its free and contact values:
  the offset's share of a misalignment is ``c / (c + r(c))``, and a linear ``r`` kept it near 0
  until ``c`` ~ 0.95, then applied the whole offset in the last frame of the ramp (measured:
  48-51 mm offset and 35-49 deg actuator steps in one 60 Hz frame at the onset and end of
  pipetting pinches);
- the alignment (the solution minus plain F_R's) moves at most its whole range per
  ``blend_s``: the offset at ``max_offset_m / blend_s`` (0.2 m/s by default, a fifth of
  the xArm 6's 1 m/s maximum TCP speed, UFactory's specification, so the arm keeps the
  rest for the human's own motion), each actuator at its range per ``blend_s``; on frames
  with no weight it decays to plain F_R at those rates instead of jumping.

:func:`alignment_errors` measures the result against the human's pads.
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
    approach_s: the robot pre-shapes for a contact from this long before it, s. A human
        reach-to-grasp lasts ~0.6-1.2 s and the hand shapes for the object over the whole
        reach (Jeannerod 1984); 1.2 s covers the sample's bare-link strikes, 0.2-0.8 s
        before the human's first pad contact.
    blend_s: the alignment blends in over the first ``blend_s`` of the approach and out
        over ``blend_s`` after a contact ends, s (smoothstep); it also sets the alignment's
        rate limits (module doc).
    close_s: the pre-shape's margin closes over this last part of the approach, s (the
        human grip aperture closes over the last ~30-40 % of a ~1 s reach: Jeannerod 1984).
    open_margin_m: during the approach each aligned pad is held this far back along its
        normal, m (a pinch opens by twice this): 10 mm per side, the order of the human
        grip's safety margin over the object's size (maximum aperture ~ object + 15-30 mm,
        Smeets & Brenner 1999), and above the pinch-centroid error left after alignment
        (3-12 mm on the sample).
    free_weight: weight of a finger not in contact relative to one in contact.
    normal_weight: w_n, m^2 per squared unit-normal difference: 0.001 -> a 10 deg normal
        error costs as much as 5.5 mm of pad position error.
    aperture_weight: weight of a pinch's aperture error relative to a pad's position error:
        100 -> 1 mm of aperture costs as much as 10 mm of position (the aperture decides
        whether the pads touch the object at all; the force limit bounds an excess).
    offset_cost_contact / offset_cost_free: r, cost of the wrist offset per m^2 relative to
        a pad's position error, in contact (small: the arm is free to carry the pinch to
        the object) and off contact (large: the free hand follows the human's wrist);
        interpolated log-linearly in the contact weight (module doc).
    max_offset_m: the wrist offset is clamped to this norm, m (a retargeting error larger
        than this is not a contact alignment problem).
    smooth: mu, weight of the alignment's change from the previous frame, m^2 per rad^2
        (and per m^2).
    max_iters: LM iterations per frame.
    opposition_cos: a thumb and finger pad are opposed when their normals' cosine is
        below this (the solver blends a pinch in over +-0.2 around it).
    squeeze_m: a pinch's aperture is commanded this much inside the human's, m: a
        position-servoed pinch makes grip force only by commanding past the surface, and the
        glove's aperture error is a few mm (measured, module doc); the hand's force limit
        caps what the excess squeezes.
    """

    contact_n: float = 0.3
    approach_s: float = 1.2
    blend_s: float = 0.3
    close_s: float = 0.35
    open_margin_m: float = 0.01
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
        if min(self.contact_n, self.approach_s, self.close_s, self.open_margin_m, self.normal_weight,
               self.max_offset_m, self.smooth, self.squeeze_m) < 0 or not 0 <= self.free_weight <= 1:
            raise ConfigError(f"ContactConfig: weights, margins and times must be >= 0 (free_weight in [0, 1]), got {self}")
        if not 0 < self.blend_s <= self.approach_s or self.close_s > self.approach_s - self.blend_s:
            raise ConfigError(f"ContactConfig: need 0 < blend_s <= approach_s and close_s <= approach_s - blend_s "
                              f"(the pads align before they close), got blend_s={self.blend_s}, "
                              f"approach_s={self.approach_s}, close_s={self.close_s}")
        if self.open_margin_m > 0 and self.close_s == 0:
            raise ConfigError(f"ContactConfig: open_margin_m={self.open_margin_m} needs close_s > 0 (the margin "
                              "closes over close_s before the contact); set open_margin_m=0 for no pre-shape margin")
        if self.max_iters < 1 or not 0 < self.offset_cost_contact <= self.offset_cost_free:
            raise ConfigError("ContactConfig: max_iters >= 1 and 0 < offset_cost_contact <= offset_cost_free required")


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


@dataclass(frozen=True)
class ContactSchedule:
    """What the alignment targets per frame and pad (:func:`contact_schedule`).

    weight: (N, n_fingers) in [0, 1]. source: (N, n_fingers) int, the frame whose human pad
    is the target (the frame itself in contact and after it; the contact's first frame
    during its approach). open_m: (N, n_fingers) m, how far the pad is held back along its
    normal (the pre-shape margin; 0 in contact).
    """

    weight: np.ndarray
    source: np.ndarray
    open_m: np.ndarray

    def gather(self, per_frame: np.ndarray, held: np.ndarray | None = None) -> np.ndarray:
        """(N, n_fingers, 3) per-frame human pads or normals -> the scheduled targets.

        held: (N,) bool, frames whose own retargeting holds (a held glove frame): their
        targets become NaN *after* gathering, so a held frame at a contact's onset does
        not take away the targets of the whole approach that is aimed at it."""
        out = np.array(np.asarray(per_frame)[self.source, np.arange(self.source.shape[1])], float)
        if held is not None:
            out[np.asarray(held, bool)] = np.nan
        return out


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """C1 ramp from 0 (x <= 0) to 1 (x >= 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def contact_schedule(pad_force_n: np.ndarray, t_s: np.ndarray, config: ContactConfig = ContactConfig()) -> ContactSchedule:
    """The alignment's schedule per frame and pad (module doc).

    Args:
        pad_force_n: (N, n_fingers) the human's pad normal force (denoised), N.
        t_s: (N,) frame times, s, increasing.
    Returns:
        in contact (force > ``contact_n``): weight 1, the frame's own pad, no margin. Within
        ``approach_s`` before a contact: the weight ramps 0 -> 1 over the first ``blend_s``,
        the target is the contact's first frame and the margin ``open_margin_m`` closes to 0
        over the last ``close_s`` (no margin where the previous contact ended less than
        ``approach_s`` before: the pads are still aligned). After a contact: the frame's own
        pad, the weight ramping 1 -> 0 over ``blend_s`` (where an approach and a release
        overlap, the larger weight's).
    """
    f = np.nan_to_num(np.asarray(pad_force_n, float))
    t = np.asarray(t_s, float)
    if f.ndim != 2 or t.shape != (len(f),):
        raise ConfigError(f"contact_schedule: pad forces (N, F) and times (N,), got {f.shape} and {t.shape}")
    if len(t) > 1 and not (np.diff(t) > 0).all():
        raise ConfigError("contact_schedule: frame times must increase")
    cfg = config
    N, F = f.shape
    frame = np.arange(N)
    weight, source, open_m = np.zeros((N, F)), np.tile(frame[:, None], (1, F)), np.zeros((N, F))
    for j in range(F):
        on = f[:, j] > cfg.contact_n
        idx = np.flatnonzero(on)
        if not idx.size:
            continue
        gap = np.diff(idx) > 1
        onsets, ends = idx[np.r_[True, gap]], idx[np.r_[gap, True]]
        k = np.searchsorted(t[onsets], t, side="left")  # the next onset at or after each frame
        ahead = np.where(k < len(onsets), t[onsets[np.minimum(k, len(onsets) - 1)]] - t, np.inf)
        m = np.searchsorted(t[ends], t, side="right") - 1  # the last end at or before each frame
        behind = np.where(m >= 0, t - t[ends[np.maximum(m, 0)]], np.inf)
        a = _smoothstep((cfg.approach_s - ahead) / cfg.blend_s)
        r = _smoothstep(1 - behind / cfg.blend_s)
        approach = ~on & (a > 0) & (a >= r)
        weight[:, j] = np.where(on, 1.0, np.maximum(a, r))
        source[approach, j] = onsets[k[approach]]
        # the margin keeps an unaligned hand's pads off the object; a contact that follows the
        # last within approach_s (a stroke, a re-grip) finds the pads still in place: none
        fresh = np.r_[True, t[onsets[1:]] - t[ends[:-1]] > cfg.approach_s]
        held_open = approach & fresh[np.minimum(k, len(onsets) - 1)]
        if cfg.open_margin_m > 0:  # then close_s > 0 (validated)
            open_m[held_open, j] = cfg.open_margin_m * _smoothstep(ahead[held_open] / cfg.close_s)
    return ContactSchedule(weight, source, open_m)


def contact_weights(pad_force_n: np.ndarray, t_s: np.ndarray, config: ContactConfig = ContactConfig()) -> np.ndarray:
    """Per-frame, per-pad contact weights in [0, 1]: :func:`contact_schedule`'s ``weight``
    (1 in contact, smoothstep ramps in over the approach's first ``blend_s`` and out over
    ``blend_s`` after). pad_force_n (N, n_fingers) N; t_s (N,) s."""
    return contact_schedule(pad_force_n, t_s, config).weight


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


def _opposition(cos: float, opposition_cos: float) -> float:
    """How much a thumb-finger pair counts as a pinch, 0..1, from their normals' cosine:
    1 below ``opposition_cos - 0.2``, 0 above ``opposition_cos + 0.2`` (a smooth switch)."""
    return float(np.clip((opposition_cos + 0.2 - cos) / 0.4, 0.0, 1.0))


class ContactRetargeter:
    """Contact-aware F_R for one hand (module doc); keeps the previous frame for warm starts
    and for the alignment's rate limits.

    Args:
        spec: the robot hand. config: settings. thumb: the name of the opposing finger.
    """

    def __init__(self, spec: HandSpec, config: ContactConfig = ContactConfig(), thumb: str = "thumb"):
        if thumb not in spec.fingers:
            raise ConfigError(f"hand {spec.name} has no finger {thumb!r} ({spec.fingers})")
        self.spec, self.config = spec, config
        self.kin = HandKinematics(spec)
        self.thumb = spec.fingers.index(thumb)
        self._n_act = len(self.kin.lower)
        # the alignment's rate limits: its whole range within one blend (module doc)
        self.actuator_speed_rad_s = (self.kin.upper - self.kin.lower) / config.blend_s
        self.offset_speed_m_s = config.max_offset_m / config.blend_s
        self.reset()

    def reset(self, a0: np.ndarray | None = None) -> None:
        """Forget the previous frame; start from ``a0`` (default mid-range), no offset and
        no alignment."""
        a = 0.5 * (self.kin.lower + self.kin.upper) if a0 is None else np.clip(a0, self.kin.lower, self.kin.upper)
        self.x_prev = np.concatenate([a, np.zeros(3)])
        self._dev = np.zeros(self._n_act)  # the previous frame's actuators minus plain F_R's

    def _residual(self, x, plan):
        """The weighted residual vector of one frame's cost (module doc) at ``x``."""
        cfg = self.config
        tips, nrm = self.kin.pads_and_jacobians(x[:self._n_act])[:2]
        d = x[self._n_act:]
        free, target, normals, c, single, pinch, r = plan
        th = self.thumb
        out = []
        for f in range(len(tips)):
            # the plain target is the hand's own shape (hand frame: the wrist offset does not
            # move it); a contact target is where the object is (the offset moves the pad)
            out.append(np.sqrt(cfg.free_weight * (1 - c[f])) * (tips[f] - free[f]))
            if single[f] > 0:
                out.append(np.sqrt(single[f]) * (tips[f] + d - target[f]))
                out.append(np.sqrt(cfg.normal_weight * single[f]) * (nrm[f] - normals[f]))
        for j, p in pinch:
            v = tips[j] - tips[th]
            L = np.linalg.norm(v)
            u = v / max(L, 1e-9)
            aperture = max(np.linalg.norm(target[j] - target[th]) - cfg.squeeze_m, 0.0)
            out.append(np.sqrt(p) * (0.5 * (tips[j] + tips[th]) + d - 0.5 * (target[j] + target[th])))
            out.append(np.sqrt(cfg.aperture_weight * p) * np.array([L - aperture]))
            out.append(np.sqrt(cfg.normal_weight * p) * np.concatenate([nrm[th] - u, nrm[j] + u]))
        out.append(np.sqrt(r) * d)
        return np.concatenate(out)

    def _jacobian(self, x, plan, res):
        J = np.empty((len(res), len(x)))
        for i in range(len(x)):  # forward differences: 9 small FK evaluations
            xe = x.copy()
            xe[i] += 1e-6
            J[:, i] = (self._residual(xe, plan) - res) / 1e-6
        return J

    def _project(self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, d_prev: np.ndarray, d_step: float) -> np.ndarray:
        """Into the frame's feasible set: actuators in [lo, hi]; the offset within ``d_step``
        of the previous frame's, then within ``max_offset_m`` (projections onto balls that
        hold ``d_prev``, so the second keeps the first's bound)."""
        x = x.copy()
        n = self._n_act
        x[:n] = np.clip(x[:n], lo[:n], hi[:n])
        step = x[n:] - d_prev
        s = np.linalg.norm(step)
        if s > d_step:
            x[n:] = d_prev + step * (d_step / s)
        norm = np.linalg.norm(x[n:])
        if norm > self.config.max_offset_m:
            x[n:] *= self.config.max_offset_m / norm
        return x

    def _plan(self, free, contact, normals, weight, open_m):
        cfg = self.config
        c = np.clip(np.asarray(weight, float), 0, 1)
        target = contact - np.asarray(open_m, float)[:, None] * normals  # held back along the normal
        th = self.thumb
        pinch = []
        if c[th] > 0:
            for j in np.flatnonzero(c > 0):
                if j != th:
                    p = min(c[j], c[th]) * _opposition(float(normals[j] @ normals[th]), cfg.opposition_cos)
                    if p > 0:
                        pinch.append((int(j), p))
        single = c.copy()  # what a pad's own (press) terms keep beside its pinch terms
        for j, p in pinch:
            single[j] -= p
        single[th] -= max((p for _, p in pinch), default=0.0)
        cmax = float(c.max()) if c.size else 0.0
        r = cfg.offset_cost_free ** (1 - cmax) * cfg.offset_cost_contact ** cmax
        return free, target, normals, c, np.maximum(single, 0.0), pinch, r

    def solve(self, free: np.ndarray, contact: np.ndarray, normals: np.ndarray, weight: np.ndarray,
              open_m: np.ndarray | None = None, plain: np.ndarray | None = None, dt_s: float = 1 / 60
              ) -> tuple[np.ndarray, np.ndarray]:
        """One frame.

        Args:
            free: (n_fingers, 3) the plain (scaled) targets, m, hand base frame.
            contact: (n_fingers, 3) the human's unscaled pad centres, m, same frame.
            normals: (n_fingers, 3) the human's pad normals (unit), same frame.
            weight: (n_fingers,) contact weights in [0, 1].
            open_m: (n_fingers,) m, each pad's target held back along its normal (default 0).
            plain: (n_act,) this frame's plain F_R solution, rad: the alignment (the solution
                minus it) is rate limited; None: the solution itself is.
            dt_s: time since the previous frame, s.
        Returns:
            (actuators (n_act,) rad, wrist offset (3,) m). Becomes the next warm start.
        """
        cfg, n = self.config, self._n_act
        plan = self._plan(free, contact, normals, weight, np.zeros(len(weight)) if open_m is None else open_m)
        centre = (np.asarray(plain, float) + self._dev) if plain is not None else self.x_prev[:n]
        da = self.actuator_speed_rad_s * dt_s
        lo_a, hi_a = np.clip(centre - da, self.kin.lower, self.kin.upper), np.clip(centre + da, self.kin.lower, self.kin.upper)
        lo, hi = np.concatenate([lo_a, np.full(3, -np.inf)]), np.concatenate([hi_a, np.full(3, np.inf)])
        d_prev, d_step = self.x_prev[n:].copy(), self.offset_speed_m_s * dt_s
        # the reference: plain F_R plus the previous frame's alignment (follows the human)
        x_ref = self._project(np.concatenate([centre, d_prev]), lo, hi, d_prev, d_step)
        x = x_ref.copy()
        mu = cfg.smooth
        res = self._residual(x, plan)
        cost = res @ res
        for _ in range(cfg.max_iters):
            J = self._jacobian(x, plan, res)
            g = J.T @ res + mu * (x - x_ref)
            H = J.T @ J + (mu + 1e-6) * np.eye(len(x))
            # active set: an actuator at a bound whose descent points outwards stays there
            free_v = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
            step = np.zeros_like(x)
            step[free_v] = -np.linalg.solve(H[np.ix_(free_v, free_v)], g[free_v])
            for _ in range(4):  # backtracking on the projected step
                x_new = self._project(x + step, lo, hi, d_prev, d_step)
                res_n = self._residual(x_new, plan)
                dx = x_new - x_ref
                if res_n @ res_n + mu * (dx @ dx) <= cost + mu * ((x - x_ref) @ (x - x_ref)):
                    break
                step = 0.5 * step
            else:
                break
            done = np.max(np.abs(x_new - x)) < 1e-5
            x, res, cost = x_new, res_n, res_n @ res_n
            if done:
                break
        self._commit(x, plain)
        return x[:n].copy(), x[n:].copy()

    def _commit(self, x: np.ndarray, plain: np.ndarray | None) -> None:
        self.x_prev = x
        self._dev = x[:self._n_act] - plain if plain is not None else np.zeros(self._n_act)

    def _release(self, plain: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A frame with no contact weight: the alignment decays to plain F_R at its rate limits."""
        n = self._n_act
        da = self.actuator_speed_rad_s * dt_s
        dev = np.sign(self._dev) * np.maximum(np.abs(self._dev) - da, 0.0)
        d = self.x_prev[n:]
        norm = np.linalg.norm(d)
        d = d * (max(norm - self.offset_speed_m_s * dt_s, 0.0) / norm) if norm > 0 else d
        x = np.concatenate([np.clip(plain + dev, self.kin.lower, self.kin.upper), d])
        self._commit(x, plain)
        return x[:n].copy(), x[n:].copy()

    def retarget(self, free: np.ndarray, contact: np.ndarray, normals: np.ndarray, weight: np.ndarray,
                 plain: np.ndarray | None = None, *, t_s: np.ndarray, open_m: np.ndarray | None = None
                 ) -> ContactRetargetResult:
        """A sequence: every argument of :meth:`solve` with a leading frame axis N (contact and
        normals as scheduled: :meth:`ContactSchedule.gather`), and ``t_s`` (N,) the frame
        times, s. Frames with a non-finite target hold the previous solution (flagged).
        ``plain`` (N, n_act): the plain F_R solution; the alignment is added to it within the
        rate limits, and on frames with no contact weight it decays back to it (the same
        minimiser without contacts, solved once already)."""
        free, contact, normals = (np.asarray(v, float) for v in (free, contact, normals))
        weight = np.asarray(weight, float)
        t = np.asarray(t_s, float)
        F = len(self.spec.fingers)
        N = len(free)
        open_m = np.zeros((N, F)) if open_m is None else np.asarray(open_m, float)
        if free.ndim != 3 or free.shape[1:] != (F, 3) or contact.shape != free.shape or normals.shape != free.shape \
                or weight.shape != free.shape[:2] or open_m.shape != weight.shape or t.shape != (N,) \
                or (plain is not None and np.shape(plain) != (N, self._n_act)):
            raise ConfigError(f"hand {self.spec.name}: targets, contacts and normals must be (N, {F}, 3), weights and "
                              f"margins (N, {F}), times (N,) and plain F_R (N, {self._n_act}); got {free.shape}, "
                              f"{contact.shape}, {normals.shape}, {weight.shape}, {open_m.shape}, {t.shape}, "
                              f"{None if plain is None else np.shape(plain)}")
        if N > 1 and not (np.diff(t) > 0).all():
            raise ConfigError(f"hand {self.spec.name}: frame times must increase")
        dts = np.r_[np.median(np.diff(t)) if N > 1 else 1 / 60, np.diff(t)]
        acts, off = np.empty((N, self._n_act)), np.zeros((N, 3))
        held = ~(np.isfinite(free).all(axis=(1, 2)) & np.isfinite(contact).all(axis=(1, 2))
                 & np.isfinite(normals).all(axis=(1, 2)))
        for i in range(N):
            if held[i]:
                acts[i], off[i] = self.x_prev[:self._n_act], self.x_prev[self._n_act:]
                continue
            pl = None if plain is None else np.asarray(plain[i], float)
            if pl is not None and not weight[i].any():
                acts[i], off[i] = self._release(pl, dts[i])
                continue
            acts[i], off[i] = self.solve(free[i], contact[i], normals[i], weight[i], open_m[i], pl, dts[i])
        return ContactRetargetResult(acts, off, weight, held)
