"""The whole body's IK over blocks of frames: root, spine and neck chains,
clavicles, the four limbs (two-bone analytic solve with the elbow's and
knee's swivel), hands and feet (docs/solve.md).

Conventions: world Y up, metres inside, actor facing +Z at calibration;
quaternions (w, x, y, z) (quat.py); outputs are local rotations (F, J, 4)
and local translations (F, J, 3) in the character's units.
"""
from __future__ import annotations

import functools

import numpy as np

from .. import quat as Q
from . import ik, parallel
from . import swivel_prior as SP
from .calibrate import Calibration
from .filters import moving_mean
from .options import SolveOptions
from .rig import tpose_m
from .targets import block_targets, sensor_targets


def _chain_between(skel, top: int, bottom: int) -> list[int]:
    """Joints from top (exclusive) down to bottom (inclusive), or [] if bottom is not below top."""
    ch = skel.chain(bottom)
    if top not in ch:
        return []
    return ch[ch.index(top) + 1:]


IK_BLOCK = 4096   # frames per block: the arrays of a block stay in the CPU cache


def solve_ik(character, cal: Calibration, wpos, wquat, rate_hz, opts: SolveOptions, chest_ok=True,
             block: int | None = None, progress=None, contacts_out: dict | None = None):
    """All frames at once. wpos (F,S,3) m world, wquat (F,S,4).
    Returns local rotations (F,J,4), local translations (F,J,3) in character units, report.
    character: the skeleton the sensors' targets are reached on, the actor
    model (retarget.actor_model; the character itself when it is the
    actor's). contacts_out: receives the feet's planted frames
    (targets.sensor_targets).

    The sensor targets (and the foot lock, which looks along time) are made
    for the whole take; the IK itself is frame-independent and runs on
    blocks of `block` frames so its arrays stay in cache (a loop over a few
    dozen blocks, not over frames), shared among opts.workers processes
    (mocap7.parallel) on a long take."""
    sk = character.skeleton
    F = wpos.shape[0]
    block = block or IK_BLOCK
    irep: dict = {}
    workers = opts.workers if opts.workers and opts.workers > 0 else parallel.default_workers(F)
    tg = sensor_targets(character, cal, wpos, wquat, rate_hz, opts, chest_ok, irep, threads=min(workers, 2),
                        contacts_out=contacts_out)
    alloc = parallel.shared_empty if workers > 1 else np.empty
    loc = alloc((F, sk.n, 4))
    trans = alloc((F, sk.n, 3))
    tpose = tpose_m(character)

    # the swivel's cost is smoothed along time: each block is solved with a margin of
    # frames on both sides (the filter's reach), and only its own frames are kept
    box = _swivel_box(rate_hz)
    margin = 3 * (box // 2)

    def run(ab):
        a, b = ab
        a0, b0 = max(0, a - margin), min(F, b + margin)
        sub = {k: (v[a0:b0] if isinstance(v, np.ndarray) else v) for k, v in tg.items()}
        return _ik_block(character, cal, sub, opts, chest_ok, loc[a:b], trans[a:b], tpose,
                         keep=slice(a - a0, b - a0), box=box)

    blocks = [(a, min(F, a + block)) for a in range(0, F, block)]
    reps = parallel.run_blocks(run, blocks, workers, progress)
    acc: dict = {}
    for (a, b), brep in zip(blocks, reps):
        for k, v in brep.items():
            acc[k] = acc.get(k, 0.0) + v * (b - a)
    irep["ik_workers"] = min(workers, len(blocks))
    for k, v in acc.items():
        if k.endswith("_unreach"):
            irep.setdefault("unreachable_fraction", {})[k[:-8]] = round(v / F, 4)
        else:
            irep[k] = round(v / F, 4 if k.endswith("_fraction") else 3)
    return loc, trans, irep


def ik_block(character, cal: Calibration, tg: dict, opts: SolveOptions, chest_ok=True, tpose=None):
    """The IK of one block of targets a caller made itself (the live solve,
    online.py, with its own foot contacts): tg holds sensor_targets' keys for
    the block's frames (and is extended in place). The swivel's cost is not
    averaged along time (that looks ahead). Returns local rotations (n, J, 4),
    local translations (n, J, 3) in character units, and the report values."""
    n = tg["wpos"].shape[0]
    J = character.skeleton.n
    loc, trans = np.empty((n, J, 4)), np.empty((n, J, 3))
    irep = _ik_block(character, cal, tg, opts, chest_ok, loc, trans, tpose or tpose_m(character))
    return loc, trans, irep




def _ik_block(character, cal, tg, opts, chest_ok, loc, trans, tpose=None, keep=slice(None), box=1):
    """The IK of one block of frames (see solve_ik): writes every joint's
    local rotation and translation (character units) for the frames `keep`
    (of the block's) into loc (frames, J, 4) and trans (frames, J, 3); the
    joints the IK does not set keep the T-pose.
    box: the swivel cost's moving-mean width (frames). Returns report values."""
    sk = character.skeleton
    um = sk.units_m
    roles = character.roles
    F = tg["wpos"].shape[0]
    grot_T, gpos_T = tpose or tpose_m(character)
    tpose_local = np.asarray(character.tpose, dtype=float)
    irep: dict = {}
    block_targets(character, cal, tg, opts, chest_ok, grot_T, gpos_T, irep)
    kin = _Kin(sk, tpose_local, F)
    G, P = kin.G, kin.P
    set_global, fk_from = kin.set_global, kin.refresh

    # ---- root / hips
    hips = roles["hips"]
    g_h, p_h = tg["g_h"], tg["p_h"]
    # position: the hips' own position channels if it has them, else move the top-most joint that has
    movers = [j for j in sk.chain(hips) if sk.has_position(j)] or [sk.chain(hips)[0]]
    mover = movers[-1]
    set_global(hips, g_h)
    if mover == hips:
        par = sk.parents[hips]
        kin.set_trans(hips, p_h if par < 0 else Q.inv_rotate(G[:, par], p_h - P[:, par]))
    else:
        # shift the mover so the hips land on target (ancestors keep their T-pose rotation)
        delta = p_h - P[:, hips]
        par = sk.parents[mover]
        kin.set_trans(mover, kin.trans_m(mover) + (delta if par < 0 else Q.inv_rotate(G[:, par], delta)))
    D_h = Q.mul(g_h, Q.conj(grot_T[hips]))

    # ---- spine to chest, neck to head
    chest = roles["chest"]
    head = roles["head"]
    g_head, p_head = tg["g_head"], tg["p_head"]
    D_head = Q.mul(g_head, Q.conj(grot_T[head]))
    if chest_ok:
        g_c, p_c = tg["g_c"], tg["p_c"]
        D_c = Q.mul(g_c, Q.conj(grot_T[chest]))
    else:
        # six sensors: the chest takes a share of the hips-to-head rotation
        D_c = Q.slerp(D_h, D_head, np.full(F, 0.6))
        p_c = None
    _bend_chain(sk, hips, chest, D_h, D_c, grot_T, gpos_T, kin, p_c, irep, "spine")
    # the head in human range of the chest (the neck chain shares what is left)
    D_head = _clamp_relative(D_c, D_head, np.radians(NECK_LIMIT_DEG))
    _bend_chain(sk, chest, head, D_c, D_head, grot_T, gpos_T, kin, p_head, irep, "neck")
    # everything else hanging off the trunk keeps its T-pose locals until solved
    # ---- limbs: the clavicles, then all four limbs at once
    limbs = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        ua, fa, hd = roles[f"{side}_upper_arm"], roles[f"{side}_forearm"], roles[f"{side}_hand"]
        cl = roles.get(f"{side}_shoulder")
        g_hand, p_wrist = tg[f"g_{side}_hand"], tg[f"p_{side}_wrist"]
        if cl is not None and cl in sk.chain(ua):
            _clavicle(sk, cl, ua, p_wrist, grot_T, gpos_T, G, P, set_global, D_c, sgn)
            for j in _chain_between(sk, cl, ua):
                fk_from(j)          # the clavicle moved: refresh down to the shoulder
        limbs.append(dict(a=ua, b=fa, c=hd, target=p_wrist, g_end=g_hand, kind="arm", D_body=D_c,
                          twist_share=opts.forearm_twist, normal_end=tg.get(f"n_{side}_arm"),
                          swivel=opts.elbow_swivel, name=f"{side}_arm", prior_weight=opts.elbow_prior,
                          soft=opts.soft_reach_m, D_lower=tg.get(f"D_{side}_forearm")))
    for side in ("left", "right"):
        limbs.append(dict(a=roles[f"{side}_upper_leg"], b=roles[f"{side}_lower_leg"], c=roles[f"{side}_foot"],
                          target=tg[f"p_{side}_ankle"], g_end=tg[f"g_{side}_foot"], kind="leg", D_body=D_h,
                          twist_share=0.0, normal_end=tg[f"n_{side}_leg"], swivel="normal",
                          name=f"{side}_leg", prior_weight=opts.knee_prior, soft=opts.leg_soft_reach_m,
                          D_lower=tg.get(f"D_{side}_shank")))
    reach: dict = {}
    _solve_limbs(sk, limbs, grot_T, gpos_T, kin, reach, box)
    for k, v in reach.items():
        irep[f"{k}_unreach"] = v
    kin.write_into(loc, trans, um, keep)
    return irep


WRITE_CHUNK = 512  # frames per pass of _Kin.write_into (J joints x 4 x 8 bytes a frame: ~45 KB)


@functools.lru_cache(maxsize=16)
def _subtrees(parents: tuple) -> tuple:
    """Each joint's subtree (itself first) of the hierarchy `parents` (made
    once per skeleton, not per block)."""
    kids = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    out = []
    for j in range(len(parents)):
        sub, stack = [], [j]
        while stack:
            x = stack.pop()
            sub.append(x)
            stack.extend(kids[x])
        out.append(tuple(sub))
    return tuple(out)


class _Lazy:
    """`X[:, j]` access to a per-joint function (keeps the helpers' array syntax)."""

    def __init__(self, fn):
        self.fn = fn

    def __getitem__(self, key):
        return self.fn(key[1])


class _Kin:
    """Forward kinematics of one block, lazily and per joint.

    Each joint's global rotation and position is its own contiguous (F, 4) /
    (F, 3) array, computed when first asked for and dropped (with its
    subtree's) when the joint or an ancestor is set; joints never asked for
    cost nothing. Local rotations not set stay the T-pose constants,
    translations the offsets (metres)."""

    def __init__(self, sk, tpose_local, F):
        self.sk, self.F = sk, F
        self.tl = tpose_local
        self.off_m = sk.offsets * sk.units_m
        self.L: dict = {}
        self.T: dict = {}
        self.Gc: dict = {}
        self.Pc: dict = {}
        self.subtree = _subtrees(tuple(int(p) for p in sk.parents))
        self.G = _Lazy(self.glob)
        self.P = _Lazy(self.pos)

    def local(self, j):
        return self.L.get(j, self.tl[j])

    def trans_m(self, j):
        return self.T.get(j, self.off_m[j])

    def glob(self, j):
        g = self.Gc.get(j)
        if g is None:
            p = self.sk.parents[j]
            lj = self.local(j)
            if p < 0:
                g = np.broadcast_to(lj, (self.F, 4)) if lj.ndim == 1 else lj
            else:
                g = Q.mul(self.glob(p), lj)
            self.Gc[j] = g
        return g

    def pos(self, j):
        x = self.Pc.get(j)
        if x is None:
            p = self.sk.parents[j]
            t = self.trans_m(j)
            if p < 0:
                x = np.broadcast_to(t, (self.F, 3)) if t.ndim == 1 else t
            else:
                x = self.pos(p) + Q.rotate(self.glob(p), t)
            self.Pc[j] = x
        return x

    def _drop(self, j, rotations=True, own_position=True):
        """Forget what depends on joint j: the globals of its subtree
        (rotations) and the positions below it, and its own position unless
        only its rotation changed (own_position=False: a joint's position
        hangs on its ancestors alone)."""
        for d in self.subtree[j]:
            if rotations:
                self.Gc.pop(d, None)
            if own_position or d != j:
                self.Pc.pop(d, None)

    def set_global(self, j, g):
        p = self.sk.parents[j]
        self.L[j] = g if p < 0 else Q.inv_mul(self.glob(p), g)
        self._drop(j, own_position=False)
        self.Gc[j] = g

    def set_globals(self, joints, g, parents_g=None):
        """set_global of several joints at once, g (n, F, 4); no joint may
        lie in another's subtree or be its parent. parents_g: the parents'
        globals stacked (n, F, 4) if the caller has them (else gathered)."""
        par = [self.sk.parents[j] for j in joints]
        if min(par) < 0:
            for j, gj in zip(joints, g):
                self.set_global(j, gj)
            return
        if parents_g is None:
            parents_g = Q.stack([self.glob(p) for p in par])
        loc = Q.inv_mul(parents_g, g)
        for i, j in enumerate(joints):
            self.L[j] = loc[i]
            self._drop(j, own_position=False)
            self.Gc[j] = g[i]

    def set_chain(self, chain, g):
        """set_global of a chain of joints at once (each the parent of the
        next, the first's parent unchanged), g (n, F, 4)."""
        p = self.sk.parents[chain[0]]
        if p < 0:
            for j, gj in zip(chain, g):
                self.set_global(j, gj)
            return
        prev = np.empty_like(g)
        prev[0] = self.glob(p)
        prev[1:] = g[:-1]
        loc = Q.inv_mul(prev, g)
        self._drop(chain[0], own_position=False)
        for i, j in enumerate(chain):
            self.L[j] = loc[i]
            self.Gc[j] = g[i]

    def set_trans(self, j, t_m):
        self.T[j] = t_m
        self._drop(j, rotations=False)

    def refresh(self, j):
        self._drop(j)

    def write_into(self, loc, trans, um, keep=slice(None)):
        """The locals and translations of this block, frames `keep`, into loc
        (frames, J, 4) and trans (frames, J, 3, in units of um metres): the
        joints the IK set, and the T-pose for the others."""
        src = []
        for j in range(self.sk.n):
            q = self.L.get(j)
            src.append(self.tl[j] if q is None else (q[keep] if q.ndim > 1 else q))
        # each joint's column is a strided write across the frames: a chunk of frames at a
        # time keeps the rows being filled in the cache (one pass over memory, not one per joint)
        n = loc.shape[0]
        for c0 in range(0, n, WRITE_CHUNK):
            c1 = min(n, c0 + WRITE_CHUNK)
            dst = loc[c0:c1]
            for j, q in enumerate(src):
                dst[:, j] = q if q.ndim == 1 else q[c0:c1]
        trans[:] = self.sk.offsets                      # the offsets, in the character units
        for j, t in self.T.items():
            trans[:, j] = (t[keep] if t.ndim > 1 else t) / um


def _bend_chain(sk, top, bottom, D_top, D_bottom, grot_T, gpos_T, kin, target, irep, name):
    """Joints strictly below `top` down to `bottom` share the rotation from
    D_top to D_bottom by their height along the chain; then the chain swings
    so `bottom` reaches `target` (if given)."""
    chain = _chain_between(sk, top, bottom)
    if not chain:
        return
    P = kin.P
    # cumulative length fractions of each joint's position along the chain
    pts = [gpos_T[top]] + [gpos_T[j] for j in chain]
    seg = np.linalg.norm(np.diff(np.array(pts), axis=0), axis=-1)
    total = max(seg.sum(), 1e-9)
    # the joint's rotation acts on the segment below it: weight by where that segment sits
    cum = np.cumsum(seg) / total  # at each chain joint's position
    w = np.array([1.0 if j == bottom or i + 1 >= len(cum) else 0.5 * (cum[i] + cum[i + 1])
                  for i, j in enumerate(chain)])
    # slerp(D_top, D_bottom, w) for all joints at once: D_top exp(w log(D_top^-1 D_bottom));
    # the bottom joint (w = 1) is D_bottom itself
    D = Q.empty((len(chain),) + D_bottom.shape)
    mid = np.flatnonzero(w != 1.0)
    if len(mid):
        rv = Q.to_rotvec(Q.inv_mul(D_top, D_bottom))
        D[mid] = Q.mul(D_top, _scaled_rotvecs(rv, w[mid]))
    D[w == 1.0] = D_bottom
    g = Q.mul(D, grot_T[chain][:, None])                   # the chain's globals (m, F, 4)
    if target is not None and len(chain) >= 2:
        # swing: rotate the joints above `bottom` about the first chain joint so bottom hits
        # the target; bottom's position from the chain's globals and offsets (the first
        # joint's own position does not depend on them)
        first = chain[0]
        p_first = P[:, first]
        cur = np.sum(Q.rotate(g[:-1], kin.off_m[chain[1:]][:, None]), axis=0)
        want = target - p_first
        S = Q.between(cur, want)
        ang = Q.angle(S)
        lim = np.radians(25.0)
        over = ang > lim
        if np.any(over):
            # the swing limited to lim about the same axis (within the limit it is the
            # shortest rotation itself: no round trip through the rotation vector)
            rv = Q.to_rotvec(S[over])
            S[over] = Q.from_rotvec(rv * (lim / np.maximum(ang[over], 1e-9))[:, None])
        irep[f"{name}_reach_swing_deg_mean"] = round(float(np.degrees(ang).mean()), 3)
        g[:-1] = Q.mul(S, g[:-1])
    kin.set_chain(chain, g)


def _scaled_rotvecs(rv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """quat.from_rotvec(w[:, None, None] * rv) (m, F, 4) for rotation vectors
    rv (F, 3) and scales w (m,): rv's length taken once, each scale's
    rotation made from (F,) rows (cos and sin of the half angles, the
    vector part rv times w sin(h) / (w |rv|))."""
    ang = Q.norm(rv)
    out = Q.empty(w.shape + rv.shape[:-1] + (4,))
    for i, wi in enumerate(w.tolist()):
        a = ang * wi
        h = 0.5 * a
        np.cos(h, out=out[i, :, 0])
        small = a <= 1e-12
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.sin(h) / a
        if np.any(small):
            k[small] = 0.5 - a[small] * a[small] / 48.0
        k *= wi
        for c in range(3):
            np.multiply(rv[:, c], k, out=out[i, :, c + 1])
    return out


def _clavicle(sk, cl, ua, p_wrist, grot_T, gpos_T, G, P, set_global, D_chest, sgn):
    """Lift the clavicle when the hand rises above the shoulder (up to 30 deg)
    and swing it forward when the hand crosses the body or reaches forward
    (up to 25 deg), in the chest's frame."""
    base = P[:, cl]
    to_hand = p_wrist - base
    # in the chest's T-pose frame
    loc_hand = Q.inv_rotate(D_chest, to_hand)
    h = Q.unit(loc_hand)
    up = h[:, 1]              # above the shoulder
    across = -sgn * h[:, 0]   # towards the other side
    fwd = h[:, 2]
    elev = np.clip(up - 0.2, 0.0, None) * 0.35             # radians of lift
    prot = np.clip(across + 0.1, 0.0, None) * 0.25 + np.clip(fwd - 0.3, 0, None) * 0.1
    # rotation: lift about the forward axis (0, 0, sgn) (lifts the +X (left) side upwards for
    # the left clavicle), protraction about the vertical axis (0, -sgn, 0) (swings it
    # forwards): qz = (cz, 0, 0, sz), qy = (cy, 0, sy, 0) and their product qy qz written out
    hz = 0.5 * np.minimum(elev, np.radians(30))
    hy = 0.5 * np.minimum(prot, np.radians(25))
    cz, sz = np.cos(hz), np.sin(hz) * sgn
    cy, sy = np.cos(hy), np.sin(hy) * -sgn
    q = Q.empty(hz.shape + (4,))
    for i, (a, b) in enumerate(((cy, cz), (sy, sz), (sy, cz), (cy, sz))):
        np.multiply(a, b, out=q[:, i])
    Dl = Q.mul(D_chest, q)
    set_global(cl, Q.mul(Dl, grot_T[cl]))


BEND_MOTION = {"arm": (0.0, 0.0, 1.0), "leg": (0.0, 0.0, -1.0)}   # T-pose: elbows bend forward, knees backward
POLE = {"arm": (0.0, -1.0, -0.3), "leg": (0.0, 0.0, 1.0)}         # body-relative: elbows down and back, knees forward


def _rows(idx: list):
    """An index list as a slice where its indices are consecutive (rows of the
    stacked limbs as views, not gathered copies), else the list itself."""
    if idx and idx == list(range(idx[0], idx[-1] + 1)):
        return slice(idx[0], idx[-1] + 1)
    return idx


def _solve_limbs(sk, limbs, grot_T, gpos_T, kin, reach, box=1):
    """Two-bone IK of several limbs at once, stacked on a leading axis.

    Each limb is a dict: joints a (base), b (middle), c (end), target (F, 3)
    for c, g_end (F, 4) the end's global rotation from its sensor, kind
    ("arm" / "leg"), D_body (F, 4) the trunk rotation its pole follows,
    twist_share (of the end's twist given to the lower bone), normal_end
    (F, 3) the paper's normal vector, swivel ("wrist": the most probable
    wrist, else the normal vector), name (for reach), prior_weight (the
    weight of the learned elbow or knee direction, 0: none), soft (its soft
    reach, metres). box: the swivel cost's
    moving-mean width in frames."""
    P = kin.P
    A = [l["a"] for l in limbs]
    B = [l["b"] for l in limbs]
    C = [l["c"] for l in limbs]
    kinds = [l["kind"] for l in limbs]
    base = Q.stack([P[:, a] for a in A])                          # (n, F, 3)
    target = Q.stack([l["target"] for l in limbs])
    L1 = np.linalg.norm(gpos_T[B] - gpos_T[A], axis=-1)[:, None]   # (n, 1)
    soft = np.array([[l["soft"]] for l in limbs])                   # (n, 1)
    L2 = np.linalg.norm(gpos_T[C] - gpos_T[B], axis=-1)[:, None]
    dir1_T = Q.unit(gpos_T[B] - gpos_T[A])                          # (n, 3)
    dir2_T = Q.unit(gpos_T[C] - gpos_T[B])
    hinge_T = Q.unit(Q.cross(dir1_T, np.array([BEND_MOTION[k] for k in kinds])))
    D_end = Q.mul(Q.stack([l["g_end"] for l in limbs]), Q.conj(grot_T[C])[:, None])
    # the base-to-target distance and axis, once for the swivel and the triangle
    axis = target - base
    d = Q.norm(axis)
    u = Q.unscale(axis, np.maximum(d, 1e-12))
    # the limb bends in the plane whose normal is the end sensor's hinge axis (made in sensor_targets)
    sw = [i for i, l in enumerate(limbs) if l["kind"] == "arm" and l["swivel"] == "wrist"]
    nv = [i for i in range(len(limbs)) if i not in sw]
    i_sw, i_nv = _rows(sw), _rows(nv)
    bend_n = np.empty_like(u)
    if nv:
        bend_n[i_nv] = Q.cross(u[i_nv], Q.stack([limbs[i]["normal_end"] for i in nv]))
    if sw:
        prior = None
        wp = np.array([limbs[i]["prior_weight"] for i in sw], dtype=float)
        if wp.any():
            # where people hold their elbows with the hand so (swivel_prior.py), weighed;
            # the arms' bodies are the chest (one D for all)
            side = np.array([1.0 if limbs[i]["name"].startswith("left") else -1.0 for i in sw])
            D_c = limbs[sw[0]]["D_body"]
            R_c = SP.body_matrix(D_c)                  # one conversion for both arms, both steps
            phi = SP.limb_features(D_c, base[i_sw], target[i_sw], D_end[i_sw], (L1[i_sw] + L2[i_sw])[:, 0],
                                   dir2_T[i_sw], hinge_T[i_sw], side, R_body=R_c)
            prior = SP.predict(SP.load("arm"), phi, D_c, side, R_body=R_c) * wp[:, None, None]
        bend_n[i_sw] = _swivel_by_wrist(base[i_sw], target[i_sw], L1[i_sw], L2[i_sw], D_end[i_sw], dir1_T[i_sw],
                                        dir2_T[i_sw], hinge_T[i_sw], soft[i_sw], box=box, prior=prior,
                                        du=(d[i_sw], u[i_sw]))
    # (vectors times a number each with quat.scale, a component at a time; bend_n's length
    # once for the weight and the unit)
    ln = Q.norm(bend_n)
    w = np.clip(ln / 0.4, 0.0, 1.0)
    pole = Q.rotate(Q.stack([l["D_body"] for l in limbs]),
                    np.array([POLE[k] for k in kinds])[:, None])
    pole -= Q.scale(u, Q.dot(pole, u))
    bend = Q.scale(Q.unscale(bend_n, np.maximum(ln, 1e-12)), w)
    bend += Q.scale(Q.unit(pole), 1 - w)
    legs = [i for i, l in enumerate(limbs) if l["kind"] == "leg" and l["prior_weight"]]
    i_legs = _rows(legs)
    if legs:
        # where people hold their knees with the foot so (swivel_prior.py), added with its
        # weight to the unit bend direction (perpendicular to the hip-ankle axis)
        side = np.array([1.0 if limbs[i]["name"].startswith("left") else -1.0 for i in legs])
        wl = np.array([limbs[i]["prior_weight"] for i in legs], dtype=float)
        D_h = limbs[legs[0]]["D_body"]
        R_h = SP.body_matrix(D_h)
        phi = SP.limb_features(D_h, base[i_legs], target[i_legs], D_end[i_legs],
                               (L1[i_legs] + L2[i_legs])[:, 0], dir2_T[i_legs], hinge_T[i_legs], side, R_body=R_h)
        b_l = bend[i_legs]
        b_l -= Q.scale(u[i_legs], Q.dot(b_l, u[i_legs]))
        bend[i_legs] = Q.unit(b_l) + SP.predict(SP.load("leg"), phi, D_h, side, R_body=R_h) * wl[:, None, None]
    upper, lower, ratio, normal = ik.two_bone_directions(base, target, L1, L2, bend, soft=soft,
                                                         min_angle=np.radians(25), du=(d, u))
    unreach = np.mean(ratio > 1.0, axis=-1)
    for i, l in enumerate(limbs):
        reach[l["name"]] = float(unreach[i])
    # the bones' directions are unit by the triangle's construction, the normal unit and
    # perpendicular to both
    D1 = ik.frame_rotation(dir1_T[:, None], hinge_T[:, None], upper, normal, True)
    D2 = ik.frame_rotation(dir2_T[:, None], hinge_T[:, None], lower, normal, True)
    lw = [i for i, l in enumerate(limbs) if l.get("D_lower") is not None]
    for i in lw:
        # the sensor rides on the lower bone (a strap around the wrist or the ankle): that bone's
        # turn is measured, so the middle joint is one lower bone back from the end along it and
        # the upper bone points at it, bending about the lower bone's hinge
        D1[i], D2[i] = _lower_known(base[i], target[i], float(L2[i, 0]), limbs[i]["D_lower"], dir1_T[i], dir2_T[i],
                                    hinge_T[i])
    tw = [i for i, l in enumerate(limbs) if l["twist_share"] and l.get("D_lower") is None]
    i_tw = _rows(tw)
    if tw:
        # the lower bone takes a share of the end's twist about it (forearm pronation)
        # (the twist of W about the bone has half angle atan2(v . axis, w), taken the short way;
        # its share is the same turn scaled)
        W = Q.inv_mul(D2[i_tw], D_end[i_tw])
        ax = dir2_T[i_tw][:, None]
        t, w0 = Q.dot(W[..., 1:], ax), W[..., 0]
        half = np.where(np.hypot(t, w0) > 1e-9, np.arctan2(t * np.sign(w0 + 1e-300), np.abs(w0)), 0.0)
        half = half * np.array([limbs[i]["twist_share"] for i in tw])[:, None]
        # D2 (cos h, sin h ax) = cos h D2 + sin h (D2 (0, ax)): the product with the constant
        # pure quaternion (0, ax) is one matrix product per limb
        D2t = D2[i_tw]
        twisted = Q.scale(Q.mul(D2t, np.concatenate([np.zeros(ax.shape[:-1] + (1,)), ax], axis=-1)),
                          np.sin(half))
        twisted += Q.scale(D2t, np.cos(half))
        D2[i_tw] = twisted
    # the globals: the base, joints between base and middle (twist bones) follow it, the middle, then the end
    g_A = Q.mul(D1, grot_T[A][:, None])
    kin.set_globals(A, g_A)
    for i in range(len(limbs)):
        for j in _chain_between(sk, A[i], B[i])[:-1]:
            kin.set_global(j, Q.mul(D1[i], grot_T[j]))
    g_B = Q.mul(D2, grot_T[B][:, None])
    # (the middle joints' parents are the bases themselves unless twist bones lie between)
    kin.set_globals(B, g_B, g_A if all(sk.parents[b] == a for a, b in zip(A, B)) else None)
    limit = np.radians(np.array([WRIST_LIMIT_DEG if k == "arm" else ANKLE_LIMIT_DEG for k in kinds]))[:, None]
    # wrist / ankle in human range: the end's rotation relative to the bone above, from the T-pose
    # (within the range D2 rel is the end's own rotation: only the frames beyond it are redone)
    D_endc = _clamp_relative(D2, D_end, limit)
    g_c = Q.mul(D_endc, grot_T[C][:, None])
    under = [b in sk.chain(c) for b, c in zip(B, C)]
    for i in range(len(limbs)):
        if under[i]:
            for j in _chain_between(sk, B[i], C[i])[:-1]:
                kin.set_global(j, Q.mul(D2[i], grot_T[j]))
    if all(under):
        kin.set_globals(C, g_c, g_B if all(sk.parents[c] == b for b, c in zip(B, C)) else None)
    else:
        for i in range(len(limbs)):
            if under[i]:
                kin.set_global(C[i], g_c[i])
            else:
                # the end is not under the middle joint (a game rig's IK-style foot): set it directly
                kin.set_global(C[i], Q.mul(D_end[i], grot_T[C[i]]))




def _lower_known(base, target, L2: float, D_lower, dir1_T, dir2_T, hinge_T):
    """The upper and lower bones' turns (D1, D2 (F, 4)) of a limb whose lower bone's turn D_lower
    (F, 4) is measured: the middle joint at target - L2 (D_lower dir2_T), the upper bone from the
    base (F, 3) towards it, its hinge the lower bone's hinge made perpendicular to it (measured on a
    waving arm strapped at the wrist: elbows 0.5 cm, where the triangle to the end with this bend
    direction gave 1.6)."""
    low = Q.rotate(D_lower, dir2_T)
    mid = target - Q.scale(low, np.full(low.shape[0], L2))
    up = Q.unit(mid - base)
    n = Q.rotate(D_lower, hinge_T)
    n = n - Q.scale(up, Q.dot(n, up))
    n = Q.unit(n)
    D1 = ik.frame_rotation(dir1_T, hinge_T, up, n, True)
    return D1, np.asarray(D_lower, dtype=float)


WRIST_LIMIT_DEG = 85.0    # the hand from the forearm (flexion/extension reach ~80 deg)
ANKLE_LIMIT_DEG = 60.0    # the foot from the shank
NECK_LIMIT_DEG = 80.0     # the head from the chest




def _clamp_relative(D: np.ndarray, D_end: np.ndarray, limit) -> np.ndarray:
    """The rotations (..., F, 4) whose turn from D (D^-1 D_end) is limited to
    `limit` radians about the same axis: D_end itself where it is within the
    limit, D times the shortened turn elsewhere (only those frames computed);
    limit broadcasts against (..., F)."""
    rel = Q.inv_mul(D, D_end)
    ang = Q.angle(rel)
    over = ang > limit
    if not np.any(over):
        return D_end
    idx = np.nonzero(over)
    k = np.broadcast_to(limit, over.shape)[idx] / np.maximum(ang[idx], 1e-12)
    out = D_end.copy(order="K")
    out[idx] = Q.mul(D[idx], Q.from_rotvec(Q.to_rotvec(rel[idx]) * k[:, None]))
    return out




WRIST_SIGMA_DEG = (60.0, 40.0, 80.0)   # human ranges: pronation (twist about the forearm), deviation, flexion
SWIVEL_SAMPLES = 8    # candidates around the axis (refined by a parabola): 12 measured the same with the learned prior
SWIVEL_SMOOTH_S = 0.067   # the time scale (about a Gaussian's sigma) over which the swivel's cost is averaged


def _swivel_box(rate_hz: float) -> int:
    """Odd moving-mean width whose three passes have about SWIVEL_SMOOTH_S of spread."""
    sig = SWIVEL_SMOOTH_S * rate_hz
    w = int(round(np.sqrt(4.0 * sig * sig + 1.0)))
    return max(1, w | 1)


def _swivel_by_wrist(base, target, L1, L2, D_end, dir1_T, dir2_T, hinge_T, soft, K=SWIVEL_SAMPLES, box=1,
                     prior=None, du=None):
    """The elbow's swivel that makes the wrist's rotation the most probable.

    For candidate swivels phi about the shoulder-to-wrist axis u, the hand's
    rotation relative to the forearm W(phi) is split into its twist about the
    forearm (pronation), its turn about the elbow's hinge axis (deviation)
    and about the third axis (flexion), each weighed by its human range
    (WRIST_SIGMA_DEG). Swiveling turns the whole limb rigidly about u, so
    W(phi) = conj(D2_0) R_u(-phi) D_end = R_u'(-phi) W_0 with u' = conj(D2_0) u,
    and with c, s = cos, sin(-phi/2), W(phi) = c W0 + s P: the squared
    weighted rotation vector and |v|^2 are each A + B cos(phi) + C sin(phi).
    One solve at phi = 0 gives the coefficients, every candidate's cost
    follows in closed form, and the best of K is refined by a parabola.

    Along time the coefficients are averaged (box: moving-mean width in
    frames, three passes) so that of two near-equal swivels the one that
    stays best wins and the choice does not flicker. phi is measured from a
    reference direction that turns with u; the average is taken in a frame
    carried along (the reference's own turn from frame to frame, accumulated:
    parallel transport for small steps), so it compares the same physical
    swivels even where the reference spins (an arm pointing along it).
    prior (n, F, 3): a direction the elbow is likely in, its length the
    prior's weight: a von Mises term -2 prior . bend(phi) joins each
    candidate's cost (its own form B cos(phi) + C sin(phi); not averaged).
    Arrays are stacked limbs: base, target (n, F, 3), D_end (n, F, 4), L1, L2
    (n, 1), dir1_T, dir2_T, hinge_T (n, 3); du: the base-to-target distance
    and unit axis if made already. Returns bend directions (n, F, 3) for
    two_bone."""
    if du is None:
        axis = target - base
        d = Q.norm(axis)
        du = (d, Q.unscale(axis, np.maximum(d, 1e-12)))
    d, u = du
    # the reference a = u x Z = (u_y, -u_x, 0), or u x X = (0, u_z, -u_y) for an arm along Z
    a = np.zeros_like(u)
    a[..., 0] = u[..., 1]
    np.negative(u[..., 0], out=a[..., 1])
    along = Q.norm(a) < 1e-6
    if np.any(along):
        a[along] = Q.cross(u[along], np.array([1.0, 0.0, 0.0]))
    a = Q.unit(a)
    b = Q.cross(u, a)
    # the limb bent towards a (phi = 0): the lower bone runs (de - L1 cos_a) u - L1 sin_a a
    de, cos_a, sin_a, _ = ik.reach_geometry(d, L1, L2, soft, np.radians(25), angle=False)
    lower = Q.scale(u, de - L1 * cos_a)
    lower -= Q.scale(a, L1 * sin_a)
    lower /= L2[..., None]
    # (a x u is -b exactly: the same two products, subtracted the other way)
    D2_0 = ik.frame_rotation(dir2_T[:, None], hinge_T[:, None], lower, -b, True)
    W0 = Q.inv_mul(D2_0, D_end)
    up = Q.inv_rotate(D2_0, u)
    # P = (0, up) * W0, of which only the vector part is used: the product's terms
    # without the zero scalar's (the same sums, in the same order)
    v0 = W0[..., 1:]
    v1 = np.empty_like(up)
    tmp = np.empty(up.shape[:-1])
    w0 = W0[..., 0]
    for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):    # (up w0 + up x v0)_i, as _MUL_TERMS adds it
        np.multiply(up[..., i], w0, out=v1[..., i])
        np.multiply(up[..., j], v0[..., k], out=tmp)
        v1[..., i] += tmp
        np.multiply(up[..., k], v0[..., j], out=tmp)
        v1[..., i] -= tmp
    axes = np.stack([dir2_T, hinge_T, Q.unit(Q.cross(dir2_T, hinge_T))], axis=-2)   # (n, 3, 3), rows
    inv_sig2 = 1.0 / np.radians(np.array(WRIST_SIGMA_DEG)) ** 2
    A0, A1 = v0 @ np.swapaxes(axes, -1, -2), v1 @ np.swapaxes(axes, -1, -2)
    qa, qb, qg = (A0 * A0) @ inv_sig2, (A0 * A1) @ inv_sig2, (A1 * A1) @ inv_sig2
    na, nb, ng = Q.dot(v0, v0), Q.dot(v0, v1), Q.dot(v1, v1)
    # c^2 = (1 + cos phi)/2, s^2 = (1 - cos phi)/2, 2cs = -sin phi
    coef = np.empty((6,) + u.shape[:-1])
    for i, (x, y, op) in enumerate(((qa, qg, np.add), (qa, qg, np.subtract), (na, ng, np.add),
                                    (na, ng, np.subtract))):
        op(x, y, out=coef[(0, 1, 3, 4)[i]])
    coef[(0, 1, 3, 4), ] *= 0.5                     # the weighted squared rotation vector, |v|^2 = sin^2(angle/2)
    np.negative(qb, out=coef[2])
    np.negative(nb, out=coef[5])
    shift = np.zeros(u.shape[:-1])
    if box > 1 and u.shape[-2] > 1:
        # the reference's turn about u from frame to frame: the previous reference projected
        # on this frame's plane, against this one (equal to carrying it over by the shortest
        # rotation but for the square of u's step): phi_t + shift_t names the same swivel
        ap = a[..., :-1, :]
        turn = np.arctan2(-Q.dot(ap, b[..., 1:, :]), Q.dot(ap, a[..., 1:, :]))
        shift[..., 1:] = np.cumsum(turn, axis=-1)
        cs_, sn_ = np.cos(shift), np.sin(shift)
        t1, t2 = np.empty_like(shift), np.empty_like(shift)

        def turn_(cf, sign):
            """B cos(phi) + C sin(phi) as a function of phi + sign * shift (both pairs), in
            place: B cs - sign C sn and sign B sn + C cs (the same products and sums)."""
            for i in (1, 4):
                B, Cc = cf[i], cf[i + 1]
                np.multiply(B, cs_, out=t1)
                np.multiply(Cc, sn_, out=t2)
                np.multiply(B, sn_, out=B)
                np.multiply(Cc, cs_, out=Cc)
                (np.add if sign > 0 else np.subtract)(Cc, B, out=Cc)
                (np.subtract if sign > 0 else np.add)(t1, t2, out=B)

        # averaged as functions of psi = phi + shift, then back in each frame's own phi
        # (only differences of shift matter)
        turn_(coef, 1.0)
        for _ in range(3):
            coef = moving_mean(coef, box, axis=-1)
        turn_(coef, -1.0)
    psis = np.linspace(0, 2 * np.pi, K, endpoint=False)    # candidates in the frame's own phi
    ex = (slice(None),) + (None,) * shift.ndim
    cph, sph = np.cos(psis)[ex], np.sin(psis)[ex]
    # each candidate's cost, (K, n, F), with two scratch arrays (the same arithmetic as
    # written out: quad = c0 + c1 cos + c2 sin, k = 2 arcsin(sv) / sv, cost = k^2 quad)
    shp = (K,) + shift.shape
    quad, tmp = np.empty(shp), np.empty(shp)
    np.multiply(coef[1], cph, out=quad)
    quad += coef[0]
    np.multiply(coef[2], sph, out=tmp)
    quad += tmp
    # the log map from the vector part: angle = 2 arcsin(|v|) (the sign of w does not matter here)
    sv = np.multiply(coef[4], cph)
    sv += coef[3]
    np.multiply(coef[5], sph, out=tmp)
    sv += tmp
    np.clip(sv, 0.0, 1.0, out=sv)
    np.sqrt(sv, out=sv)
    costs = np.arcsin(sv)
    costs *= 2.0
    tiny = sv <= 1e-9
    np.maximum(sv, 1e-9, out=sv)
    costs /= sv
    costs[tiny] = 2.0
    costs *= costs
    costs *= quad
    if prior is not None:
        # a von Mises prior on the bend direction: -2 log p = -2 prior . direction (+ const)
        pa_, pb_ = Q.dot(prior, a), Q.dot(prior, b)
        np.multiply(cph, pa_, out=quad)
        np.multiply(sph, pb_, out=tmp)
        quad += tmp
        quad *= 2.0
        costs -= quad
    # the first least cost (np.argmin over K), a candidate at a time: (n, F) compares
    # in the cache instead of a reduction along the strided first axis (a transposed copy)
    k = np.zeros(shift.shape, dtype=np.intp)
    c0 = costs[0].copy()
    for j in range(1, K):
        better = np.less(costs[j], c0)
        np.copyto(c0, costs[j], where=better)
        k[better] = j
    # the neighbours' costs by flat index (candidate k of cell i is at k M + i)
    M = c0.size
    cell = np.arange(M).reshape(shift.shape)
    flat = costs.reshape(-1)
    cm = flat.take(np.where(k == 0, K - 1, k - 1) * M + cell)
    cp = flat.take(np.where(k == K - 1, 0, k + 1) * M + cell)
    den = cm - 2 * c0 + cp
    off = np.where(den > 1e-12, 0.5 * (cm - cp) / np.where(den > 1e-12, den, 1.0), 0.0)
    ph = psis[k] + np.clip(off, -0.5, 0.5) * (2 * np.pi / K)
    out = Q.scale(a, np.cos(ph))
    out += Q.scale(b, np.sin(ph))
    return out
