"""Numba kernels of the geometry checks: forward kinematics of z-revolute chains, capsule
clearances and the Jacobian condition number, one compiled call per query.

The chains are the ones :func:`drivers.description.build_pinocchio_arm` builds: every joint is a
revolute joint about its own z axis (``JointModelRZ``) and joint ``i``'s parent is joint ``i - 1``,
so joint ``i``'s world placement is ``T_i = T_{i-1} @ M_i @ Rz(q_i)`` with the fixed placements
``M_i`` taken from the Pinocchio model. ``safety/geometry.py`` holds the reference path on
Pinocchio + coal; ``tests/test_safety_geometry.py`` checks that both agree.

Layouts (``A`` arms, arm ``a`` has ``n_a`` joints, ``offset[a] = sum(n_b for b < a)``):

* ``placements`` (sum n_a, 4, 4): ``M_i`` of every joint, arm after arm.
* ``tcp`` (A, 4, 4): the TCP frame in the last joint's frame.
* ``base_xyz`` (A, 3): the arm's root body origin in the world [m].
* ``points`` (A, n_max + 2, 3): per arm the root origin, the joint origins, then the TCP [m].
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "PAIR_TABLE",
    "chain_points",
    "segment_distance",
    "pair_clearances",
    "evaluate_clearances",
    "condition_number",
    "closest_approach",
    "workspace_points",
    "workspace_path_points",
    "motion_clearances",
    "condition_numbers",
]

PAIR_TABLE = -1
"""``pair_j`` value of a capsule-versus-table pair."""


@njit(cache=True)
def _chain_fk(placements, offset, n, q, transforms):
    """World placements of one arm's joints: ``transforms[i]`` of joint i (1..n), ``transforms[0]`` the world."""
    T0 = transforms[0]
    for row in range(4):
        for col in range(4):
            T0[row, col] = 1.0 if row == col else 0.0
    for i in range(1, n + 1):
        M = placements[offset + i - 1]
        prev = transforms[i - 1]
        c = np.cos(q[i - 1])
        s = np.sin(q[i - 1])
        T = transforms[i]
        for r in range(3):
            # row r of prev @ M, then the columns mixed by Rz(q)
            a0 = prev[r, 0] * M[0, 0] + prev[r, 1] * M[1, 0] + prev[r, 2] * M[2, 0]
            a1 = prev[r, 0] * M[0, 1] + prev[r, 1] * M[1, 1] + prev[r, 2] * M[2, 1]
            a2 = prev[r, 0] * M[0, 2] + prev[r, 1] * M[1, 2] + prev[r, 2] * M[2, 2]
            T[r, 0] = a0 * c + a1 * s
            T[r, 1] = -a0 * s + a1 * c
            T[r, 2] = a2
            T[r, 3] = prev[r, 0] * M[0, 3] + prev[r, 1] * M[1, 3] + prev[r, 2] * M[2, 3] + prev[r, 3]
        T[3, 0] = 0.0
        T[3, 1] = 0.0
        T[3, 2] = 0.0
        T[3, 3] = 1.0


@njit(cache=True)
def chain_points(placements, offset, n, tcp, base_xyz, q, transforms, points):
    """Fill ``points`` (n + 2, 3) with the root origin, joint origins and TCP of one arm [m].

    ``transforms`` (n + 1, 4, 4) receives the world and the joints' world placements.
    """
    _chain_fk(placements, offset, n, q, transforms)
    T = transforms[n]
    for k in range(3):
        points[0, k] = base_xyz[k]
        for i in range(1, n + 1):
            points[i, k] = transforms[i, k, 3]
        points[n + 1, k] = T[k, 0] * tcp[0, 3] + T[k, 1] * tcp[1, 3] + T[k, 2] * tcp[2, 3] + T[k, 3]


@njit(cache=True)
def _segment_distance(px, py, pz, ux, uy, uz, qx, qy, qz, vx, vy, vz):
    """Distance between segments p + s u and q + t v, s, t in [0, 1] (scalars: no allocation)."""
    rx = px - qx
    ry = py - qy
    rz = pz - qz
    a = ux * ux + uy * uy + uz * uz
    e = vx * vx + vy * vy + vz * vz
    f = vx * rx + vy * ry + vz * rz
    eps = 1e-18
    if a <= eps and e <= eps:
        s = 0.0
        t = 0.0
    elif a <= eps:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = ux * rx + uy * ry + uz * rz
        if e <= eps:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = ux * vx + uy * vy + uz * vz
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-12 * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    dx = rx + s * ux - t * vx
    dy = ry + s * uy - t * vy
    dz = rz + s * uz - t * vz
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def segment_distance(p0, p1, q0, q1):
    """Distance [m] between segments p0-p1 and q0-q1, each (3,) (Ericson, Real-Time Collision
    Detection §5.1.9: closest points by clamped parameters; zero-length and parallel segments handled)."""
    return _segment_distance(
        p0[0], p0[1], p0[2], p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2],
        q0[0], q0[1], q0[2], q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2],
    )


@njit(cache=True)
def pair_clearances(points, cap_arm, cap_start, radius, pair_i, pair_j, table_z, out):
    """Clearance [m] of every pair into ``out`` (p,): axis distance minus both radii.

    Capsule ``k`` runs from ``points[cap_arm[k], cap_start[k]]`` to the next point. A pair with
    ``pair_j == PAIR_TABLE`` is capsule ``pair_i`` against the plane ``z = table_z``. Negative
    values are penetration depths (exact for capsules).
    """
    for p in range(pair_i.shape[0]):
        i = pair_i[p]
        ai = cap_arm[i]
        si = cap_start[i]
        j = pair_j[p]
        if j == PAIR_TABLE:
            out[p] = min(points[ai, si, 2], points[ai, si + 1, 2]) - table_z - radius[i]
        else:
            aj = cap_arm[j]
            sj = cap_start[j]
            d = _segment_distance(
                points[ai, si, 0], points[ai, si, 1], points[ai, si, 2],
                points[ai, si + 1, 0] - points[ai, si, 0], points[ai, si + 1, 1] - points[ai, si, 1],
                points[ai, si + 1, 2] - points[ai, si, 2],
                points[aj, sj, 0], points[aj, sj, 1], points[aj, sj, 2],
                points[aj, sj + 1, 0] - points[aj, sj, 0], points[aj, sj + 1, 1] - points[aj, sj, 1],
                points[aj, sj + 1, 2] - points[aj, sj, 2],
            )
            out[p] = d - radius[i] - radius[j]


@njit(cache=True)
def evaluate_clearances(
    placements, offsets, n_joints, tcp, base_xyz, q_sets, cap_arm, cap_start, radius, pair_i, pair_j,
    table_z, transforms, points, clearances, tcp_xyz,
):
    """Pair clearances for several configurations of all arms at once.

    Args:
        q_sets: (K, A, n_max) joint positions [rad], one set per evaluation.
        transforms: (n_max + 1, 4, 4) scratch.
        points: (A, n_max + 2, 3) scratch.
        clearances: (K, p) output [m].
        tcp_xyz: (K, A, 3) output, TCP positions in the world [m].
    """
    n_arms = offsets.shape[0]
    for k in range(q_sets.shape[0]):
        for a in range(n_arms):
            n = n_joints[a]
            chain_points(placements, offsets[a], n, tcp[a], base_xyz[a], q_sets[k, a], transforms, points[a])
            for c in range(3):
                tcp_xyz[k, a, c] = points[a, n + 1, c]
        pair_clearances(points, cap_arm, cap_start, radius, pair_i, pair_j, table_z, clearances[k])


@njit(cache=True)
def _symmetric_eigenvalues(A, out):
    """Eigenvalues of the symmetric matrix ``A`` (m, m) into ``out`` (m,), by cyclic Jacobi (A is overwritten)."""
    m = A.shape[0]
    for _sweep in range(50):
        off = 0.0
        scale = 0.0
        for i in range(m):
            scale += A[i, i] * A[i, i]
            for j in range(i + 1, m):
                off += A[i, j] * A[i, j]
        if off <= 1e-30 * scale:
            break
        for p in range(m - 1):
            for r in range(p + 1, m):
                apr = A[p, r]
                if apr == 0.0:
                    continue
                theta = (A[r, r] - A[p, p]) / (2.0 * apr)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(m):
                    akp = A[k, p]
                    akr = A[k, r]
                    A[k, p] = c * akp - s * akr
                    A[k, r] = s * akp + c * akr
                for k in range(m):
                    apk = A[p, k]
                    ark = A[r, k]
                    A[p, k] = c * apk - s * ark
                    A[r, k] = s * apk + c * ark
    for i in range(m):
        out[i] = A[i, i]


@njit(cache=True)
def condition_number(placements, offset, n, tcp, q, length_m, transforms, jacobian, gram, eig):
    """Condition number of the TCP Jacobian with the angular rows scaled by ``length_m``.

    ``transforms`` (n + 1, 4, 4) is scratch; ``jacobian`` (6, n) receives ``[J_v; length_m * J_w]``
    in the world-aligned frame at the TCP (Pinocchio's LOCAL_WORLD_ALIGNED); ``gram`` (6, 6) and
    ``eig`` (6,) are scratch. The result
    is ``sqrt(lambda_max / lambda_min)`` of ``J J^T``: sigma_max / sigma_min over the six
    singular values (for n = 7, the six non-zero ones). Returns ``inf`` when rank-deficient.
    """
    _chain_fk(placements, offset, n, q, transforms)
    T = transforms[n]
    px = T[0, 0] * tcp[0, 3] + T[0, 1] * tcp[1, 3] + T[0, 2] * tcp[2, 3] + T[0, 3]
    py = T[1, 0] * tcp[0, 3] + T[1, 1] * tcp[1, 3] + T[1, 2] * tcp[2, 3] + T[1, 3]
    pz = T[2, 0] * tcp[0, 3] + T[2, 1] * tcp[1, 3] + T[2, 2] * tcp[2, 3] + T[2, 3]
    for i in range(n):
        Ti = transforms[i + 1]
        zx = Ti[0, 2]
        zy = Ti[1, 2]
        zz = Ti[2, 2]
        rx = px - Ti[0, 3]
        ry = py - Ti[1, 3]
        rz = pz - Ti[2, 3]
        jacobian[0, i] = zy * rz - zz * ry
        jacobian[1, i] = zz * rx - zx * rz
        jacobian[2, i] = zx * ry - zy * rx
        jacobian[3, i] = length_m * zx
        jacobian[4, i] = length_m * zy
        jacobian[5, i] = length_m * zz
    for r in range(6):
        for c in range(r, 6):
            acc = 0.0
            for i in range(n):
                acc += jacobian[r, i] * jacobian[c, i]
            gram[r, c] = acc
            gram[c, r] = acc
    _symmetric_eigenvalues(gram, eig)
    lo = eig.min()
    hi = eig.max()
    if lo <= hi * 1e-24 or hi <= 0.0:
        return np.inf
    return np.sqrt(hi / lo)


@njit(cache=True)
def closest_approach(clearances, pair_arm_a, pair_arm_b, n_arms, tol, value, pair, current):
    """Per arm, the smallest clearance among the pairs the requested motion brings closer.

    ``clearances`` (K, p) holds the rows of :func:`evaluate_clearances` for: 0 the current
    configuration; 1 + a arm ``a`` moved to its next configuration, the others kept; K - 1 (when
    K == n_arms + 2) every arm moved. A pair of arm ``a`` approaches when its clearance with ``a``
    moved is below the current one by more than ``tol``; for a pair between two arms the
    clearance used is the smaller of "``a`` moved" and "all moved" (both arms closing in).

    Outputs per arm: ``value`` (A,) that clearance [m] (``inf`` if nothing approaches), ``pair``
    (A,) its pair index (-1), ``current`` (A,) the arm's smallest current clearance [m].
    """
    k_all = clearances.shape[0] - 1 if clearances.shape[0] == n_arms + 2 else -1
    for a in range(n_arms):
        value[a] = np.inf
        pair[a] = -1
        current[a] = np.inf
    for p in range(pair_arm_a.shape[0]):
        d0 = clearances[0, p]
        for side in range(2):
            a = pair_arm_a[p] if side == 0 else pair_arm_b[p]
            if a < 0 or (side == 1 and a == pair_arm_a[p]):
                continue
            if d0 < current[a]:
                current[a] = d0
            d1 = clearances[1 + a, p]
            if k_all >= 0 and pair_arm_b[p] >= 0 and pair_arm_b[p] != pair_arm_a[p]:
                d1 = min(d1, clearances[k_all, p])
            if d1 < d0 - tol and d1 < value[a]:
                value[a] = d1
                pair[a] = p


@njit(cache=True)
def _tcp_point(placements, offset, n, tcp, q, transforms, out):
    """The TCP position of one arm at ``q`` into ``out`` (3,), world frame [m]."""
    _chain_fk(placements, offset, n, q, transforms)
    T = transforms[n]
    for k in range(3):
        out[k] = T[k, 0] * tcp[0, 3] + T[k, 1] * tcp[1, 3] + T[k, 2] * tcp[2, 3] + T[k, 3]


@njit(cache=True)
def _outside_box(p, lo, hi):
    """Distance of ``p`` (3,) from the box ``lo .. hi`` [m]: 0 inside, ``nan`` when not finite."""
    total = 0.0
    for k in range(3):
        v = p[k]
        if not np.isfinite(v):
            return np.nan
        e = max(lo[k] - v, v - hi[k], 0.0)
        total += e * e
    return np.sqrt(total)


@njit(cache=True)
def workspace_points(placements, offset, n, tcp, q_now, q_next, q_step, lo, hi, transforms, tcp_xyz, outside):
    """One arm's workspace check in one call: the TCP at ``q_now``, ``q_next`` (the rest point)
    and ``q_step`` (after this tick's step) into ``tcp_xyz`` rows 0-2 [m], and how far each lies
    outside the box ``lo .. hi`` into ``outside`` (3,) [m] (0 inside, ``nan`` when not finite:
    ``WorkspaceBox.outside_m``'s arithmetic).

    Returns ``(margin_m, travel_rad)``: the TCP's distance at ``q_now`` from the nearest face
    inside the box (0 on or outside; ``WorkspaceBox.inside_margin_m``), and the joints' travel
    ``sum |q_next - q_now|`` [rad].
    """
    _tcp_point(placements, offset, n, tcp, q_now, transforms, tcp_xyz[0])
    _tcp_point(placements, offset, n, tcp, q_next, transforms, tcp_xyz[1])
    _tcp_point(placements, offset, n, tcp, q_step, transforms, tcp_xyz[2])
    for k in range(3):
        outside[k] = _outside_box(tcp_xyz[k], lo, hi)
    margin = np.inf
    for k in range(3):  # Python's min(margin, v - lo, hi - v), comparison for comparison
        v = tcp_xyz[0, k]
        if v - lo[k] < margin:
            margin = v - lo[k]
        if hi[k] - v < margin:
            margin = hi[k] - v
    margin = max(margin, 0.0) if np.isfinite(margin) else 0.0
    travel = 0.0
    for i in range(n):
        travel += abs(q_next[i] - q_now[i])
    return margin, travel


@njit(cache=True)
def workspace_path_points(placements, offset, n, tcp, q_rows, lo, hi, transforms, tcp_xyz, outside):
    """The TCP at each of the configurations ``q_rows`` (k, n) into ``tcp_xyz`` rows 0..k-1 [m],
    and how far each lies outside the box into ``outside[:k]`` [m] (``nan``: not finite)."""
    for r in range(q_rows.shape[0]):
        _tcp_point(placements, offset, n, tcp, q_rows[r], transforms, tcp_xyz[r])
        outside[r] = _outside_box(tcp_xyz[r], lo, hi)


@njit(cache=True)
def motion_clearances(
    placements, offsets, n_joints, tcp, base_xyz, q_now, q_next, cap_arm, cap_start, radius, pair_i, pair_j,
    pair_arm_a, pair_arm_b, table_z, tol, transforms, points, q_sets, clearances, tcp_xyz, value, pair, current,
):
    """The proximity check's one call: the configuration sets :func:`closest_approach` reads
    (every arm now; each arm moved alone; with several arms, all moved) built from ``q_now``
    and ``q_next`` (A, n_max) [rad] into ``q_sets`` (A + 2, A, n_max; A + 1 rows with one arm),
    their clearances (K, p) and TCPs (K, A, 3) (:func:`evaluate_clearances`), then the closest
    approach per arm (:func:`closest_approach`).

    Returns False (and leaves the approach outputs unset) when a clearance is not finite.
    """
    n_arms = q_now.shape[0]
    k_sets = q_sets.shape[0]
    for k in range(k_sets):
        for a in range(n_arms):
            moved = k == 1 + a or (n_arms > 1 and k == n_arms + 1)
            for j in range(q_now.shape[1]):
                q_sets[k, a, j] = q_next[a, j] if moved else q_now[a, j]
    evaluate_clearances(placements, offsets, n_joints, tcp, base_xyz, q_sets, cap_arm, cap_start, radius, pair_i,
                        pair_j, table_z, transforms, points, clearances, tcp_xyz)  # fmt: skip
    for k in range(k_sets):
        for p in range(clearances.shape[1]):
            if not np.isfinite(clearances[k, p]):
                return False
    closest_approach(clearances, pair_arm_a, pair_arm_b, n_arms, tol, value, pair, current)
    return True


@njit(cache=True)
def condition_numbers(placements, offset, n, tcp, q_now, q_next, length_m, transforms, jacobian, gram, eig):
    """:func:`condition_number` at ``q_now`` and at ``q_next`` in one call: ``(kappa_now, kappa_next)``."""
    k_now = condition_number(placements, offset, n, tcp, q_now, length_m, transforms, jacobian, gram, eig)
    k_next = condition_number(placements, offset, n, tcp, q_next, length_m, transforms, jacobian, gram, eig)
    return k_now, k_next
