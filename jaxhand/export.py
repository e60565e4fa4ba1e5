"""Export a hand to MJCF (MuJoCo) and URDF, joint limits and couplings included.

Each finger is a chain of bodies/links, one per DH row: the joint turns about the local z
axis of its frame (Table I/II's ``Rz(theta)``), and the next frame sits at
``Tx(a) Rx(alpha)``. A left hand is the mirrored chain: with ``S = diag(1, 1, -1)``,
``S DH(theta, d, a, alpha) S = DH(theta, -d, a, -alpha)`` (a reflection of z leaves a
rotation about z alone), so it is again a DH chain with ``alpha -> -alpha`` and exports
stay proper rigid transforms. With a reduced description, each dependent joint follows its independent
joint: MuJoCo ``<equality><joint polycoef>`` and URDF ``<mimic>``.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._geometry import HandGeometry
from ._limits import JointLimits, joint_limits
from ._names import FINGER_SLICES, FINGERS, JOINT_NAMES

_ALPHA = {0: (np.pi / 2, 0.0, 0.0, 0.0), 1: (np.pi / 2, -np.pi / 2, 0.0, 0.0, 0.0)}


def _dh_rows(geometry: HandGeometry, f: int):
    """[(joint name, a, alpha)] of finger f (alpha mirrored for a left hand)."""
    L = np.asarray(geometry.thumb_lengths if f == 0 else geometry.finger_lengths[f - 1], float)
    if f == 0:
        a = [0.0, L[0], L[1], L[2]]
        alpha = _ALPHA[0]
    else:
        a = [L[0], 0.0, L[1], L[2], L[3]]
        alpha = _ALPHA[1]
    sgn = -1.0 if geometry.side == "left" else 1.0
    names = JOINT_NAMES[FINGER_SLICES[FINGERS[f]]]
    return [(n, ai, sgn * al) for n, ai, al in zip(names, a, alpha)]


def _quat_wxyz(R):
    R = np.asarray(R, float)
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


def _rpy(R):
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = np.asarray(R, float)
    pitch = np.arcsin(-np.clip(R[2, 0], -1, 1))
    if abs(np.cos(pitch)) > 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock
        roll = np.arctan2(-R[1, 2], R[1, 1])
        yaw = 0.0
    return roll, pitch, yaw


def _rx(al):
    c, s = np.cos(al), np.sin(al)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _fmt(v):
    return " ".join(f"{x:.12g}" for x in np.ravel(v))


def _couplings(description):
    """dependent -> list of (independent, ratio) terms and the offset, from a description's rows."""
    if description is None:
        return {}
    A = np.asarray(description.matrix)
    b = np.asarray(description.offset)
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        if name in description.names:
            continue
        cols = np.flatnonzero(np.abs(A[j]) > 1e-15)
        out[name] = ([(description.names[c], float(A[j, c])) for c in cols], float(b[j]))
    return out


def to_mjcf(geometry: HandGeometry, limits: JointLimits | None = None, description=None, name: str = "jaxhand") -> str:
    """The hand as an MJCF string (metres, radians). Sites ``<finger>_tip`` mark fingertips."""
    limits = limits or joint_limits("active")
    lo = dict(zip(JOINT_NAMES, limits.lower))
    hi = dict(zip(JOINT_NAMES, limits.upper))
    axis = "0 0 1"
    bases = np.asarray(geometry.bases, float)
    out = [f'<mujoco model={quoteattr(name)}>', '  <compiler angle="radian"/>',
           '  <default><geom type="capsule" size="0.006" rgba="0.85 0.7 0.6 1"/>'
           '<joint type="hinge" limited="true" damping="0.05"/></default>',
           '  <worldbody>', '    <body name="wrist">', '      <geom type="sphere" size="0.012"/>']
    for f, finger in enumerate(FINGERS):
        B = bases[f]
        rows = _dh_rows(geometry, f)
        out.append(f'      <body name="{finger}_base" pos="{_fmt(B[:3, 3])}" quat="{_fmt(_quat_wxyz(B[:3, :3]))}">')
        depth = 4
        for k, (jn, a, al) in enumerate(rows):
            pad = " " * (2 * depth)
            out.append(f'{pad}<body name="{jn}_link">')
            out.append(f'{pad}  <joint name="{jn}" axis="{axis}" range="{lo[jn]:.12g} {hi[jn]:.12g}"/>')
            out.append(f'{pad}  <geom type="sphere" size="0.005"/>')  # the knuckle (every moving body needs mass)
            if a > 0:
                out.append(f'{pad}  <geom fromto="0 0 0 {a:.12g} 0 0"/>')
            depth += 1
            nxt = f'pos="{a:.12g} 0 0" quat="{_fmt(_quat_wxyz(_rx(al)))}"'
            if k + 1 < len(rows):
                out.append(f'{" " * (2 * depth)}<body name="{jn}_out" {nxt}>')
                depth += 1
            else:
                out.append(f'{" " * (2 * depth)}<body name="{finger}_tip" {nxt}><site name="{finger}_tip" size="0.004"/></body>')
        while depth > 4:
            depth -= 1
            out.append(f'{" " * (2 * depth)}</body>')
        out.append('      </body>')
    out += ['    </body>', '  </worldbody>']
    cpl = _couplings(description)
    multi = {dep: terms for dep, (terms, _) in cpl.items() if len(terms) > 1}
    if multi:  # a row of a fitted map follows several joints: a fixed tendon holds the linear combination
        out.append('  <tendon>')
        for dep, terms in multi.items():
            out.append(f'    <fixed name="couple_{dep}"><joint joint="{dep}" coef="1"/>'
                       + "".join(f'<joint joint="{ind}" coef="{-ratio:.12g}"/>' for ind, ratio in terms) + '</fixed>')
        out.append('  </tendon>')
    if cpl:
        out.append('  <equality>')
        for dep, (terms, off) in cpl.items():
            if len(terms) > 1:  # tendon length (dep - sum ratio * ind) held at the offset
                out.append(f'    <tendon name="couple_{dep}" tendon1="couple_{dep}" polycoef="{off:.12g} 0 0 0 0"/>')
            elif terms:
                (ind, ratio), = terms
                out.append(f'    <joint name="couple_{dep}" joint1="{dep}" joint2="{ind}" '
                           f'polycoef="{off:.12g} {ratio:.12g} 0 0 0"/>')
            else:  # a joint the description holds constant
                out.append(f'    <joint name="couple_{dep}" joint1="{dep}" polycoef="{off:.12g} 0 0 0 0"/>')
        out.append('  </equality>')
    out.append('</mujoco>')
    return "\n".join(out) + "\n"


def to_urdf(geometry: HandGeometry, limits: JointLimits | None = None, description=None, name: str = "jaxhand") -> str:
    """The hand as a URDF string. Links ``<finger>_tip`` mark fingertips; couplings as ``<mimic>``."""
    limits = limits or joint_limits("active")
    lo = dict(zip(JOINT_NAMES, limits.lower))
    hi = dict(zip(JOINT_NAMES, limits.upper))
    axis = "0 0 1"
    cpl = _couplings(description)
    multi = [dep for dep, (terms, _) in cpl.items() if len(terms) > 1]
    if multi:
        raise ValueError(f"URDF mimic joints follow one joint, but in {description.name} {multi[0]} follows "
                         f"{len(cpl[multi[0]][0])} joints; export it as MJCF (fixed tendons hold such rows)")
    bases = np.asarray(geometry.bases, float)
    out = ['<?xml version="1.0"?>', f'<robot name={quoteattr(name)}>', '  <link name="wrist"/>']

    def origin(T_R, T_p):
        return f'<origin xyz="{_fmt(T_p)}" rpy="{_fmt(_rpy(T_R))}"/>'

    for f, finger in enumerate(FINGERS):
        B = bases[f]
        out.append(f'  <link name="{finger}_base"/>')
        out.append(f'  <joint name="{finger}_base_fixed" type="fixed"><parent link="wrist"/><child link="{finger}_base"/>'
                   f'{origin(B[:3, :3], B[:3, 3])}</joint>')
        parent, R_prev, p_prev = f"{finger}_base", np.eye(3), np.zeros(3)
        for jn, a, al in _dh_rows(geometry, f):
            child = f"{jn}_link"
            out.append(f'  <link name="{child}"/>')
            mimic = ""
            if jn in cpl and cpl[jn][0]:
                (ind, ratio), off = cpl[jn][0][0], cpl[jn][1]
                mimic = f'<mimic joint="{ind}" multiplier="{ratio:.12g}" offset="{off:.12g}"/>'
            out.append(f'  <joint name="{jn}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                       f'{origin(R_prev, p_prev)}<axis xyz="{axis}"/>'
                       f'<limit lower="{lo[jn]:.12g}" upper="{hi[jn]:.12g}" effort="1" velocity="10"/>{mimic}</joint>')
            parent, R_prev, p_prev = child, _rx(al), np.array([a, 0.0, 0.0])
        out.append(f'  <link name="{finger}_tip"/>')
        out.append(f'  <joint name="{finger}_tip_fixed" type="fixed"><parent link="{parent}"/><child link="{finger}_tip"/>'
                   f'{origin(R_prev, p_prev)}</joint>')
    out.append('</robot>')
    return "\n".join(out) + "\n"
