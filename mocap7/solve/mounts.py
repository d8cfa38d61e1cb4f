"""Which bone a hand or a foot sensor rides on, from the take.

A strap on the back of the hand or on the instep turns with the hand or the foot; a strap around
the wrist or the ankle sits above the joint, on the forearm or the shank, and turns with it (the
wrist's flexion and the ankle's do not reach it). The take tells them apart: a sensor on the
shank carries the knee with it -- a point fixed in the sensor's frame that stays one thigh's
length from the hip joint (a point fixed in the hip sensor's frame) however the leg moves; a
sensor on the foot does not, as the ankle flexes between them. Likewise the elbow for a sensor on
the forearm, one upper arm's length from the shoulder (fixed in the chest sensor's frame up to the
clavicle's play). `fixed_distance_fit` fits such a pair of points and the distance; a small
remainder over a take whose limb bends says the sensor rides on the bone above the joint.

Conventions: world frame of the solve (Y up, metres); rotations as (F, 3, 3) matrices or (w, x, y,
z) quaternions (quat.py); points in a sensor's frame (metres).
"""
from __future__ import annotations

import numpy as np

from .. import quat as Q

PRIOR_SD = (0.10, 0.10, 0.05)    # metres: how far the fitted points and distance may stray from the calibration's
FIT_FRAMES = 3000                # frames of the take the fit reads (evenly spread)
BEND_MIN = {"leg": 0.08, "arm": 0.2}    # the limb must shorten by this share of its length somewhere to tell
LOWER_RMS_M = {"leg": 0.012, "arm": 0.010}   # a remainder below this: the sensor rides on the shank / forearm
MOVED_MAX_M = {"leg": 0.01, "arm": 0.05}   # ... and the middle joint found within this of where the hold puts it
TURN_MAX_DEG = {"leg": 0.5, "arm": 1.2}   # ... and seen from the end joint within this of the hold's direction
# a hand sensor the hold found at the back of the wrist (calibrate.PLACES) rides on the forearm unless
# the take says otherwise: the elbow fixed in its frame within these (no bend needed: the place says it)
WRIST_RMS_M, WRIST_TURN_DEG = 0.015, 3.0


def fixed_distance_fit(pa, Ra, pb, Rb, a0, b0, L0, sd=PRIOR_SD, iters=40):
    """Points a (in frame A) and b (in frame B) and a distance L with |pa + Ra a - pb - Rb b| = L
    as nearly as can be over the frames: least squares (Gauss-Newton), each unknown held near its
    first guess (a0, b0, L0) by sd (metres). pa, pb (F, 3); Ra, Rb (F, 3, 3). Returns (a, b, L,
    rms of the remainder over the frames, metres)."""
    a, b, L = np.array(a0, float), np.array(b0, float), float(L0)
    w = np.array([1 / sd[0]] * 3 + [1 / sd[1]] * 3 + [1 / sd[2]]) ** 2
    x0 = np.concatenate([a, b, [L]])
    x = x0.copy()

    def cost(x):
        d = pa + Ra @ x[:3] - pb - Rb @ x[3:6]
        return float(np.sum((np.linalg.norm(d, axis=-1) - x[6]) ** 2) + np.sum(w * (x - x0) ** 2))

    lam, c = 1e-3, cost(x)
    for _ in range(iters):
        a, b, L = x[:3], x[3:6], x[6]
        d = pa + Ra @ a - pb - Rb @ b
        n = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
        u = d / n[:, None]
        r = n - L
        J = np.concatenate([np.einsum("fi,fij->fj", u, Ra), -np.einsum("fi,fij->fj", u, Rb),
                            -np.ones((len(r), 1))], axis=1)
        H = J.T @ J + np.diag(w)
        g = J.T @ r + w * (x - x0)
        # Levenberg-Marquardt: a step that does not lower the cost is damped and tried again
        while True:
            step = np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)
            c2 = cost(x + step)
            if c2 < c or lam > 1e6:
                break
            lam *= 10
        if c2 < c:
            x, c, lam = x + step, c2, lam * 0.3
        if np.linalg.norm(step) < 1e-7:
            break
    a, b, L = x[:3], x[3:6], x[6]
    d = pa + Ra @ a - pb - Rb @ b
    rms = float(np.sqrt(np.mean((np.linalg.norm(d, axis=-1) - L) ** 2)))
    return a, b, float(L), rms


STANCE_MIN_S = 0.2          # the foot must stand this long in all for its sensor's spin to tell
STANCE_SPIN_DEG_S = 18.0    # a sensor on the shank turns about this fast where its foot stands (on the foot: 0-7,
                            # a dance's pivots 17 with the fit far off)
SPIN_RMS_M = 0.024          # ... and then a looser fit says the shank: its remainder below this (a sensor on
SPIN_TURN_MAX_DEG = 2.0     # the foot leaves 2.6-8.7 cm) and the knee seen within this of the hold's direction


def _stance_spin(p_s: np.ndarray, q_s: np.ndarray, cal, k: int, start: int, rate_hz: float):
    """(median angular speed of a foot sensor where its ankle stands still and low, deg/s; seconds
    of such standing). p_s (F, 3), q_s (F, 4): the sensor's world poses; the ankle through the
    sensor's mount (the same point whatever bone it rides on)."""
    g = Q.mul(q_s, Q.conj(np.asarray(cal.mount_rot[k], float)))
    a = (p_s - Q.rotate(g, np.asarray(cal.mount_off[k], float)))[start:]
    q = q_s[start:]
    if len(a) < 5:
        return 0.0, 0.0
    v = np.linalg.norm(np.gradient(a, axis=0), axis=-1) * rate_hz
    w = np.degrees(np.concatenate([[0.0], Q.angle_between(q[1:], q[:-1])])) * rate_hz
    low = np.percentile(a[:, 1], 5)
    stand = (v < 0.05) & (a[:, 1] < low + 0.03)
    if not stand.any():
        return 0.0, 0.0
    return float(np.median(w[stand])), float(stand.sum() / rate_hz)


def _frames(F: int, start: int) -> np.ndarray:
    idx = np.arange(start, F)
    return idx[np.linspace(0, len(idx) - 1, min(len(idx), FIT_FRAMES)).astype(int)] if len(idx) else idx


def which_bones(cal, wpos: np.ndarray, wquat: np.ndarray, character, actor_T: np.ndarray, start: int,
                rate_hz: float) -> dict:
    """For each hand and foot sensor: does it ride on the hand / foot (its joint's bone) or on the
    forearm / shank above it? cal: a calibration with every sensor on its joint's bone; wpos,
    wquat (F, S, .) its world streams; actor_T (J, 3): the actor's joints in the hold (world,
    metres); frames from `start` on, at rate_hz. Returns {site: {"bone": role, "rms_cm", "bend"}}: the
    bone's role (e.g. "left_forearm"), the remainder of the fit with the middle joint (elbow /
    knee) fixed in the sensor's frame, and how much the limb bent (its largest shortening, share
    of its length: a limb that never bends cannot tell, and then the joint's own bone is kept --
    the two turn alike)."""
    r = character.roles
    sites = list(cal.sites)
    F = wpos.shape[0]
    a, b = cal.window
    idx = _frames(F, start)
    out = {}
    if len(idx) < 30:
        return out
    R = Q.to_matrix(wquat[idx])                                  # (n, S, 3, 3)
    P = wpos[idx]
    qh = np.mean(wquat[a:b], axis=0)
    n_h = np.linalg.norm(qh, axis=-1, keepdims=True)
    usable = np.all(np.isfinite(qh), axis=-1) & (n_h[:, 0] > 1e-9)    # a dead sensor (the chest) has no hold
    Rh = Q.to_matrix(np.where(usable[:, None], qh / np.where(n_h > 1e-9, n_h, 1.0), Q.IDENTITY))
    Ph = np.median(wpos[a:b], axis=0)
    for side in ("left", "right"):
        for limb, site, body, top, mid, end in (("leg", f"{side}_foot", "hip", "upper_leg", "lower_leg", "foot"),
                                                ("arm", f"{side}_hand", "chest", "upper_arm", "forearm", "hand")):
            if site not in sites or body not in sites:
                continue
            k, kb = sites.index(site), sites.index(body)
            if not (usable[k] and usable[kb]):
                continue
            j_top, j_mid, j_end = r[f"{side}_{top}"], r[f"{side}_{mid}"], r[f"{side}_{end}"]
            # first guesses from the hold: each point where the actor model puts it, in its sensor's frame
            m0 = Rh[k].T @ (actor_T[j_mid] - Ph[k])
            e0 = Rh[k].T @ (actor_T[j_end] - Ph[k])
            t0 = Rh[kb].T @ (actor_T[j_top] - Ph[kb])
            L_top = float(np.linalg.norm(actor_T[j_mid] - actor_T[j_top]))
            L_all = L_top + float(np.linalg.norm(actor_T[j_end] - actor_T[j_mid]))
            pa, Ra, pb, Rb = P[:, k], R[:, k], P[:, kb], R[:, kb]
            # the middle joint is somewhere up the limb from the sensor: a few starts along it
            up_limb = Rh[k].T @ (actor_T[j_top] - actor_T[j_end])
            up_limb /= max(np.linalg.norm(up_limb), 1e-9)
            fit = min((fixed_distance_fit(pa, Ra, pb, Rb, m0 + dl * up_limb, t0, L_top)
                       for dl in (-0.06, -0.03, 0.0, 0.03, 0.06)), key=lambda f: f[3])
            rms_mid = fit[3]
            # the middle joint found must be where the hold puts it (a hand held stiff at an angle to
            # its forearm carries the elbow too, but somewhere else)
            moved = float(np.linalg.norm(fit[0] - m0))
            # ... and in its direction from the end joint: the arm's length may be read a little off,
            # its direction not (a hand held stiff at an angle to the forearm puts the elbow off it)
            u_fit, u_hold = fit[0] - e0, m0 - e0
            turn = float(np.degrees(np.arccos(np.clip(u_fit @ u_hold / max(np.linalg.norm(u_fit) * np.linalg.norm(u_hold),
                                                                               1e-12), -1.0, 1.0))))
            reach = np.linalg.norm(pa + Ra @ e0 - (pb + Rb @ t0), axis=-1)
            bend = float(1.0 - np.percentile(reach, 5) / max(L_all, 1e-9))
            if limb == "leg":
                # where the foot stands still (planted), a sensor on the foot is still too; one on the
                # shank turns as the leg rolls over the foot
                spin, stand_s = _stance_spin(wpos[:, k], wquat[:, k], cal, k, start, rate_hz)
                fits = rms_mid < LOWER_RMS_M[limb] and turn < TURN_MAX_DEG[limb]
                spins = (stand_s >= STANCE_MIN_S and spin >= STANCE_SPIN_DEG_S and rms_mid < SPIN_RMS_M
                         and turn < SPIN_TURN_MAX_DEG)
                lower = bend >= BEND_MIN[limb] and moved < MOVED_MAX_M[limb] and (fits or spins)
            else:
                # the motion alone cannot tell a forearm from a hand held stiff (the distance to the
                # shoulder holds either way: on the shipped punch fixture it took a hand for a
                # forearm and put the elbow 5 cm off): only a sensor the hold found at the wrist
                lower = (cal.places.get(site) == "wrist" and rms_mid < WRIST_RMS_M and moved < MOVED_MAX_M[limb]
                         and turn < WRIST_TURN_DEG)
            info = {"rms_cm": round(rms_mid * 100, 2), "bend": round(bend, 3), "moved_cm": round(moved * 100, 1),
                    "turn_deg": round(turn, 1)}
            if limb == "leg":
                info.update(stance_spin_deg_s=round(spin, 1), stance_s=round(stand_s, 2))
            out[site] = dict(bone=f"{side}_{mid}" if lower else f"{side}_{end}", **info)
    return out


LOOSE_TILT_DEG = 15.0    # a foot standing flat that tilts this far away from flat over the take: a loose strap
LOOSE_BLOCK_S = 5.0     # the stances summed per block of this many seconds
LOOSE_MIN_S = 60.0       # a take shorter than this after its hold tells nothing (a dance's feet tilt 10 deg)


def _tilt(q: np.ndarray) -> np.ndarray:
    """The tilt of turns q (n, 4) from level: the horizontal part of where they take up (n, 2)
    (x, z of q's image of +Y: 0 when level; its length is about the tilt's sine)."""
    u = Q.rotate(q, np.array([0.0, 1.0, 0.0]))
    return u[:, [0, 2]]


def loose_straps(D: dict, stance: dict, start: int, rate_hz: float) -> dict:
    """Foot sensors whose strap looks loose: a foot stands flat whenever it is planted, so its
    bone's tilt from level over the stances may not drift (a straight line through time) by
    LOOSE_TILT_DEG. D: foot site -> (F, 4) the bone's turn from its T-pose (world); stance: foot
    site -> (F,) bool planted; frames from `start` on (after the hold). The other sites have no
    pose they reliably come back to (a head looks down, a hand is anywhere, a dancer's trunk
    leans): they are not judged. Returns {site: {"drift_deg", "loose"}} (empty for a take shorter
    than LOOSE_MIN_S after its hold)."""
    out = {}
    for site, q in D.items():
        pl = stance.get(site)
        F = q.shape[0]
        if pl is None or F - start < LOOSE_MIN_S * rate_hz:
            continue
        sel = np.zeros(F, dtype=bool)
        sel[start:] = pl[start:]
        if sel.sum() < 2 * rate_hz:
            continue
        t = np.arange(F)[sel] / rate_hz
        v = _tilt(q[sel])
        # a median per LOOSE_BLOCK_S of stances: a dancer's moments on her toes do not move it
        blk = np.floor((t - t[0]) / LOOSE_BLOCK_S).astype(int)
        keys = np.unique(blk)
        if keys.size < 3:
            continue
        tb = np.array([t[blk == k].mean() for k in keys])
        vb = np.array([np.median(v[blk == k], axis=0) for k in keys])
        A = np.stack([np.ones_like(tb), tb - tb.mean()], axis=1)
        coef, *_ = np.linalg.lstsq(A, vb, rcond=None)
        change = coef[1] * (tb.max() - tb.min())
        drift = float(np.degrees(np.arcsin(min(float(np.linalg.norm(change)), 1.0))))
        out[site] = {"drift_deg": round(drift, 1), "loose": bool(drift > LOOSE_TILT_DEG)}
    return out
