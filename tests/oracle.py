"""An independent plain-NumPy DH chain of Tables I and II: the oracle for FK tests.

Written from the tables directly, with full 4x4 products, sharing no code with jaxhand.
"""

import numpy as np

PI2 = np.pi / 2


def dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    T = np.zeros(np.shape(theta) + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def joint_frames(thumb_lengths, finger_lengths, bases, q, side="right"):
    """q (N, 24) -> (N, 24, 4, 4): every DH frame, the full product of Tables I and II."""
    q = np.asarray(q, float)
    S = np.diag([1.0, 1.0, -1.0, 1.0]) if side == "left" else np.eye(4)
    out = np.zeros(q.shape[:-1] + (24, 4, 4))
    L1, L2, L3 = thumb_lengths
    rows = [(0.0, 0.0, PI2), (0.0, L1, 0.0), (0.0, L2, 0.0), (0.0, L3, 0.0)]
    T = bases[0] @ S
    for j, (d, a, al) in enumerate(rows):
        T = T @ dh(q[..., j], d, a, al)
        out[..., j, :, :] = T @ S
    for k in range(4):
        L4, L5, L6, L7 = finger_lengths[k]
        rows = [(0.0, L4, PI2), (0.0, 0.0, -PI2), (0.0, L5, 0.0), (0.0, L6, 0.0), (0.0, L7, 0.0)]
        T = bases[k + 1] @ S
        for j, (d, a, al) in enumerate(rows):
            T = T @ dh(q[..., 4 + 5 * k + j], d, a, al)
            out[..., 4 + 5 * k + j, :, :] = T @ S
    return out


def tip_poses(thumb_lengths, finger_lengths, bases, q, side="right"):
    """q (N, 24) -> (N, 5, 4, 4)."""
    return joint_frames(thumb_lengths, finger_lengths, bases, q, side)[..., [3, 8, 13, 18, 23], :, :]


def random_rotation(rng):
    A = rng.normal(size=(3, 3))
    Q, R = np.linalg.qr(A)
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def random_geometry_arrays(rng):
    thumb = rng.uniform(0.015, 0.06, 3)
    fingers = rng.uniform(0.01, 0.08, (4, 4))
    bases = np.tile(np.eye(4), (5, 1, 1))
    for i in range(5):
        bases[i, :3, :3] = random_rotation(rng)
        bases[i, :3, 3] = rng.uniform(-0.05, 0.1, 3)
    return thumb, fingers, bases
