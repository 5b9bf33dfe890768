"""The plant's substep loop compiled with numba: the same algorithm as ``Plant._substep_numpy``, per finger
in scalars (about 1 us per finger-substep instead of ~200 us of small-array numpy calls).

The machine code is cached on disk (numba ``cache=True``), so only the first run on a machine compiles it
(seconds); later processes load it. numba picks the folder: ``$NUMBA_CACHE_DIR`` if set, else
``__pycache__`` beside this file if writable, else the user's cache folder (``~/.cache/numba``). An entry
is keyed on this file's content, the numba version, the Python version, the argument types and the CPU,
so an edit here or an upgrade recompiles. numba keys a function only on its own file: every jitted
function the kernel calls must stay in this file. Where no folder is writable the kernel is compiled in
memory each run (``_jit``), never an import error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit


def _jit(fn: Callable[..., Any]) -> Any:
    """``njit(cache=True)``, or plain ``njit`` when numba finds no writable cache folder (it raises
    RuntimeError "no locator available" at decoration then)."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:
        return njit(fn)


@_jit
def _solve3(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover - compiled
    """x = A^-1 b for a 3x3 system (Gaussian elimination with partial pivoting); A, b are scratch."""
    for c in range(3):
        p = c
        for r in range(c + 1, 3):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for k in range(3):
                t = A[c, k]
                A[c, k] = A[p, k]
                A[p, k] = t
            t = b[c]
            b[c] = b[p]
            b[p] = t
        for r in range(c + 1, 3):
            f = A[r, c] / A[c, c]
            for k in range(c, 3):
                A[r, k] -= f * A[c, k]
            b[r] -= f * b[c]
    for r in range(2, -1, -1):
        s = b[r]
        for k in range(r + 1, 3):
            s -= A[r, k] * x[k]
        x[r] = s / A[r, r]


@_jit
def _constrained(
    A: np.ndarray,
    rhs_mov: np.ndarray,
    rhs_stat: np.ndarray,
    stuck: np.ndarray,
    h: float,
    x: np.ndarray,
    lam: np.ndarray,
) -> None:  # pragma: no cover - compiled
    Am = np.empty((3, 3))
    b = np.empty(3)
    for r in range(3):
        if stuck[r]:
            for k in range(3):
                Am[r, k] = 1.0 if k == r else 0.0
            b[r] = 0.0
        else:
            for k in range(3):
                Am[r, k] = A[r, k]
            b[r] = rhs_mov[r]
    _solve3(Am, b, x)
    for r in range(3):
        if stuck[r]:
            s = -rhs_stat[r]
            for k in range(3):
                s += A[r, k] * x[k]
            lam[r] = s / h
        else:
            lam[r] = 0.0


@_jit
def integrate(  # pragma: no cover - compiled
    n_sub: int,
    h: float,
    lag: float,
    link_m: float,
    q: np.ndarray,
    qd: np.ndarray,
    tau_act: np.ndarray,
    tau_cmd: np.ndarray,
    seized: np.ndarray,
    stuck: np.ndarray,
    break_dir: np.ndarray,
    base_pos: np.ndarray,
    base_R: np.ndarray,
    hmat: np.ndarray,
    rotor: np.ndarray,
    gcoef: np.ndarray,
    rigid: bool,
    diag_M: np.ndarray,
    diag_C: np.ndarray,
    viscous: float,
    g_on: bool,
    g_f: np.ndarray,
    g_w: np.ndarray,
    coul: float,
    slip_Nm: float,
    breakaway: float,
    has_obj: bool,
    shape: int,
    size: np.ndarray,
    obj_mass: float,
    obj_inertia: float,
    obj_pose: np.ndarray,
    obj_vel: np.ndarray,
    anchor_b: np.ndarray,
    active: np.ndarray,
    slipped: np.ndarray,
    f_on_finger: np.ndarray,
    fn_out: np.ndarray,
    ft_out: np.ndarray,
    kn: float,
    cn: float,
    kt: float,
    ct: float,
    mu: float,
) -> None:
    n = q.shape[0]
    phi = np.empty(3)
    phid = np.empty(3)
    sn = np.empty(3)
    cs = np.empty(3)
    J = np.empty((2, 3))
    M = np.empty((3, 3))
    A = np.empty((3, 3))
    Hm = np.empty((3, 3))
    Cp = np.empty((3, 3))
    bias = np.empty(3)
    base_rhs = np.empty(3)
    rhs_mov = np.empty(3)
    kin = np.empty(3)
    limit = np.empty(3)
    sgn = np.empty(3)
    x = np.empty(3)
    lam = np.empty(3)
    tip_w_all = np.empty((n, 2))
    for _s in range(n_sub):
        px, py, th = obj_pose[0], obj_pose[1], obj_pose[2]
        cth, sth = math.cos(th), math.sin(th)
        fx_tot = 0.0
        fy_tot = 0.0
        m_tot = 0.0
        for i in range(n):
            for j in range(3):
                tau_act[i, j] += (tau_cmd[i, j] - tau_act[i, j]) * lag
            a = 0.0
            ad = 0.0
            for j in range(3):
                a += q[i, j]
                ad += qd[i, j]
                phi[j] = a
                phid[j] = ad
                sn[j] = math.sin(a)
                cs[j] = math.cos(a)
            sc = 0.0
            ss = 0.0
            for j in range(2, -1, -1):
                sc += cs[j]
                ss += sn[j]
                J[0, j] = link_m * sc
                J[1, j] = -link_m * ss
            for j in range(3):
                bias[j] = 0.0
            if has_obj:
                tfx = link_m * (sn[0] + sn[1] + sn[2])
                tfy = link_m * (cs[0] + cs[1] + cs[2])
                R = base_R[i]
                tx = base_pos[i, 0] + R[0, 0] * tfx + R[0, 1] * tfy
                ty = base_pos[i, 1] + R[1, 0] * tfx + R[1, 1] * tfy
                tip_w_all[i, 0] = tx
                tip_w_all[i, 1] = ty
                vfx = J[0, 0] * qd[i, 0] + J[0, 1] * qd[i, 1] + J[0, 2] * qd[i, 2]
                vfy = J[1, 0] * qd[i, 0] + J[1, 1] * qd[i, 1] + J[1, 2] * qd[i, 2]
                vwx = R[0, 0] * vfx + R[0, 1] * vfy
                vwy = R[1, 0] * vfx + R[1, 1] * vfy
                dx = tx - px
                dy = ty - py
                # penetration and outward normal
                if shape == 0:
                    r = math.sqrt(dx * dx + dy * dy)
                    if r > 0.0:
                        nx = dx / r
                        ny = dy / r
                    else:
                        nx = 1.0
                        ny = 0.0
                    depth = size[0] - r
                else:
                    bx = cth * dx + sth * dy
                    by = -sth * dx + cth * dy
                    ha, hb = size[0], size[1]
                    pxx = ha - abs(bx)
                    pyy = hb - abs(by)
                    if pxx > 0.0 and pyy > 0.0:
                        if pxx < pyy:
                            nbx = 1.0 if bx >= 0.0 else -1.0
                            nby = 0.0
                            depth = pxx
                        else:
                            nbx = 0.0
                            nby = 1.0 if by >= 0.0 else -1.0
                            depth = pyy
                    else:
                        ox = bx - min(max(bx, -ha), ha)
                        oy = by - min(max(by, -hb), hb)
                        dist = math.sqrt(ox * ox + oy * oy)
                        sd = dist if dist > 0.0 else 1.0
                        nbx = ox / sd
                        nby = oy / sd
                        depth = -dist
                    nx = cth * nbx - sth * nby
                    ny = sth * nbx + cth * nby
                w = obj_vel[2]
                rvx = vwx - (obj_vel[0] - w * dy)
                rvy = vwy - (obj_vel[1] + w * dx)
                is_active = depth > 0.0
                vn = rvx * nx + rvy * ny
                fn = 0.0
                if is_active:
                    fn = kn * depth - cn * vn
                    if fn < 0.0:
                        fn = 0.0
                if is_active and active[i]:
                    awx = px + cth * anchor_b[i, 0] - sth * anchor_b[i, 1]
                    awy = py + sth * anchor_b[i, 0] + cth * anchor_b[i, 1]
                else:
                    awx = tx
                    awy = ty
                ux = tx - awx
                uy = ty - awy
                un = ux * nx + uy * ny
                utx = ux - un * nx
                uty = uy - un * ny
                vtx = rvx - vn * nx
                vty = rvy - vn * ny
                ftx = -kt * utx - ct * vtx
                fty = -kt * uty - ct * vty
                ftm = math.sqrt(ftx * ftx + fty * fty)
                cap = mu * fn
                slipping = is_active and ftm > cap
                if slipping:
                    sc2 = cap / (ftm if ftm > 0.0 else 1.0)
                    ftx *= sc2
                    fty *= sc2
                if not is_active:
                    ftx = 0.0
                    fty = 0.0
                if slipping:
                    awx = tx + ftx / kt
                    awy = ty + fty / kt
                adx = awx - px
                ady = awy - py
                anchor_b[i, 0] = cth * adx + sth * ady
                anchor_b[i, 1] = -sth * adx + cth * ady
                active[i] = is_active
                if slipping:
                    slipped[i] = True
                fox = fn * nx + ftx
                foy = fn * ny + fty
                f_on_finger[i, 0] = fox
                f_on_finger[i, 1] = foy
                fn_out[i] = fn
                ft_out[i] = math.sqrt(ftx * ftx + fty * fty)
                # the tip pushes the object with -fo; in the finger frame R^T(-fo)
                ffx = -(R[0, 0] * fox + R[1, 0] * foy)
                ffy = -(R[0, 1] * fox + R[1, 1] * foy)
                for j in range(3):
                    bias[j] = J[0, j] * ffx + J[1, j] * ffy
                fx_tot -= fox
                fy_tot -= foy
                m_tot += dx * (-foy) - dy * (-fox)
            if rigid:
                for a_ in range(3):
                    for b_ in range(3):
                        d = phi[a_] - phi[b_]
                        Hm[a_, b_] = hmat[a_, b_] * math.cos(d)
                        Cp[a_, b_] = hmat[a_, b_] * math.sin(d) * phid[b_]
                # S^T X S: reverse cumulative sums over both indices
                for r in range(3):
                    for c in range(1, -1, -1):
                        Hm[r, c] += Hm[r, c + 1]
                        Cp[r, c] += Cp[r, c + 1]
                for r in range(1, -1, -1):
                    for c in range(3):
                        Hm[r, c] += Hm[r + 1, c]
                        Cp[r, c] += Cp[r + 1, c]
                for r in range(3):
                    for c in range(3):
                        M[r, c] = Hm[r, c] + (rotor[r] if r == c else 0.0)
                        A[r, c] = M[r, c] + h * Cp[r, c] + (h * viscous if r == c else 0.0)
            else:
                for r in range(3):
                    for c in range(3):
                        M[r, c] = diag_M[r] if r == c else 0.0
                        A[r, c] = M[r, c] + (h * diag_C[r] if r == c else 0.0)
            if g_on:
                gs = 0.0
                for j in range(2, -1, -1):
                    gs += gcoef[j] * (g_f[i, 0] * cs[j] - g_f[i, 1] * sn[j])
                    bias[j] += -gs
            any_stuck = False
            for j in range(3):
                kin[j] = slip_Nm if seized[i, j] else coul
                limit[j] = breakaway if seized[i, j] else coul
                s_ = 0.0
                for k in range(3):
                    s_ += M[j, k] * qd[i, k]
                base_rhs[j] = s_ + h * (tau_act[i, j] - bias[j])
                v = qd[i, j]
                sgn[j] = (1.0 if v > 0.0 else -1.0) if v != 0.0 else break_dir[i, j]
                rhs_mov[j] = base_rhs[j] - h * kin[j] * sgn[j]
                if stuck[i, j]:
                    any_stuck = True
            _constrained(A, rhs_mov, base_rhs, stuck[i], h, x, lam)
            if any_stuck:
                breaking = False
                for j in range(3):
                    if stuck[i, j] and abs(lam[j]) > limit[j]:
                        breaking = True
                        break_dir[i, j] = -1.0 if lam[j] > 0.0 else (1.0 if lam[j] < 0.0 else 0.0)
                        stuck[i, j] = False
                if breaking:
                    for j in range(3):
                        v = qd[i, j]
                        sgn[j] = (1.0 if v > 0.0 else -1.0) if v != 0.0 else break_dir[i, j]
                        rhs_mov[j] = base_rhs[j] - h * kin[j] * sgn[j]
                    _constrained(A, rhs_mov, base_rhs, stuck[i], h, x, lam)
            for j in range(3):
                v = 0.0 if stuck[i, j] else x[j]
                if (not stuck[i, j]) and kin[j] > 0.0 and sgn[j] * v < 0.0:
                    v = 0.0
                    stuck[i, j] = True
                    break_dir[i, j] = 0.0
                qd[i, j] = v
                q[i, j] = q[i, j] + h * v
        if has_obj:
            ax = fx_tot / obj_mass
            ay = fy_tot / obj_mass
            aw = m_tot / obj_inertia
            if g_on:
                ax += g_w[0]
                ay += g_w[1]
            obj_vel[0] += h * ax
            obj_vel[1] += h * ay
            obj_vel[2] += h * aw
            obj_pose[0] += h * obj_vel[0]
            obj_pose[1] += h * obj_vel[1]
            obj_pose[2] += h * obj_vel[2]
