"""The CyberGlove's sensor layout and the rules that fill what it does not measure.

Pure arrays, no files: the glove package (calibrations, recorder), the importers of
``jaxhand.io`` (layouts such as ``cyberglove-22``) and ``data_synth``'s sensor model all
take the glove's geometry from here.
"""

from __future__ import annotations

import numpy as np

from ._names import JOINT_NAMES, joint_index
from ._typing import Side

SENSORS_22 = (
    "thumb_rotation", "thumb_mcp", "thumb_ip", "thumb_abduction",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_index_abduction",
    "ring_mcp", "ring_pip", "ring_dip", "ring_middle_abduction",
    "little_mcp", "little_pip", "little_dip", "little_ring_abduction",
    "palm_arch", "wrist_pitch", "wrist_yaw",
)
SENSORS_18 = tuple(s for s in SENSORS_22 if not s.endswith("_dip"))
# Which joints a sensor measures exactly (given the others), for the round-trip check.
WRIST = ("wrist_pitch", "wrist_yaw")
ARCH_WEIGHTS = {"index_cmc_flex": 0.2, "middle_cmc_flex": 0.3, "ring_cmc_flex": 0.8, "little_cmc_flex": 1.0}


def sensor_names(n_sensors: int) -> tuple[str, ...]:
    if n_sensors not in (18, 22):
        raise ValueError(f"a CyberGlove has 18 or 22 sensors, got {n_sensors}")
    return SENSORS_22 if n_sensors == 22 else SENSORS_18


def joint_to_sensor_matrix(n_sensors: int, thumb_cross: float = 0.3, side: Side = "right") -> np.ndarray:
    """``(n_sensors, 26)``: sensor angles from the 24 joints then wrist pitch and yaw."""
    names = sensor_names(n_sensors)
    M = np.zeros((len(names), 26))
    j = joint_index
    abd_sign = -1.0 if side == "left" else 1.0
    for i, s in enumerate(names):
        if s == "thumb_rotation":
            M[i, j("thumb_tmc_flex")], M[i, j("thumb_tmc_abd")] = 1.0, thumb_cross
        elif s == "thumb_abduction":
            M[i, j("thumb_tmc_abd")] = -1.0 * abd_sign  # angle between thumb and index opens
        elif s == "thumb_mcp":
            M[i, j("thumb_mcp_flex")] = 1.0
        elif s == "thumb_ip":
            M[i, j("thumb_ip_flex")] = 1.0
        elif s.endswith("_abduction"):
            a, b = s.split("_")[:2]  # e.g. middle_index: angle between index and middle
            # radial finger minus ulnar finger (positive abduction is radial)
            radial, ulnar = {"middle_index": ("index", "middle"), "ring_middle": ("middle", "ring"),
                             "little_ring": ("ring", "little")}[f"{a}_{b}"]
            M[i, j(f"{radial}_mcp_abd")], M[i, j(f"{ulnar}_mcp_abd")] = abd_sign, -abd_sign
        elif s == "palm_arch":
            for name, w in ARCH_WEIGHTS.items():
                M[i, j(name)] = w
        elif s in WRIST:
            M[i, 24 + WRIST.index(s)] = abd_sign if s == "wrist_yaw" else 1.0
        else:
            finger, joint = s.split("_")
            M[i, j(f"{finger}_{joint}_flex")] = 1.0
    return M


def sensor_to_joint_matrix(n_sensors, thumb_cross=0.3, side: Side = "right", dip_ratio=2 / 3, middle_abd_fraction=0.0,
                           full=False) -> np.ndarray:
    """``W (24, n)`` radians of joint per radian of sensor angle: ``q = W a``.

    Inverts the joint-to-sensor map, completed by rules for what the glove does not
    measure: the CMC joints share the palm arch in proportion to ``ARCH_WEIGHTS`` (the
    least-norm split), middle MCP abduction is ``middle_abd_fraction`` times the
    middle-index sensor (the middle finger is the reference), and on 18-sensor gloves
    DIP = ``dip_ratio`` * PIP. With ``full``, ``(26, n)``: the two wrist angles too.
    """
    names = sensor_names(n_sensors)
    M = joint_to_sensor_matrix(n_sensors, thumb_cross, side)
    j = joint_index
    rows, rhs = [], []
    row = np.zeros(26)
    row[j("middle_mcp_abd")] = 1.0
    rows.append(row)
    rhs.append((names.index("middle_index_abduction"), middle_abd_fraction))
    arch = list(ARCH_WEIGHTS)
    for a, b_ in zip(arch[:-1], arch[1:]):
        row = np.zeros(26)
        row[j(a)], row[j(b_)] = 1.0 / ARCH_WEIGHTS[a], -1.0 / ARCH_WEIGHTS[b_]
        rows.append(row)
        rhs.append(None)
    if n_sensors == 18:
        for f in ("index", "middle", "ring", "little"):
            row = np.zeros(26)
            row[j(f"{f}_dip_flex")], row[j(f"{f}_pip_flex")] = 1.0, -dip_ratio
            rows.append(row)
            rhs.append(None)
    S = np.vstack([M, np.array(rows)])
    n = len(names)
    E = np.zeros((26, n))  # sensor angles -> right-hand side of S x = E a
    E[:n] = np.eye(n)
    for r, spec in enumerate(rhs):
        if spec is not None:
            idx, frac = spec
            E[n + r, idx] = frac
    W = np.linalg.solve(S, E)
    return W if full else W[:24]


def measured_joints(n_sensors: int) -> tuple[str, ...]:
    """Joints a glove determines from its own sensors, without a rule: the thumb and the
    finger flexions (DIPs only on the 22-sensor glove). CMC joints come from the palm
    arch by a fixed split and absolute MCP abductions from relative sensors with the
    middle finger as reference, so couplings among them cannot be measured by the glove."""
    sensor_names(n_sensors)
    out = [n for n in JOINT_NAMES if n.startswith("thumb_")]
    for f in ("index", "middle", "ring", "little"):
        out += [f"{f}_mcp_flex", f"{f}_pip_flex"] + ([f"{f}_dip_flex"] if n_sensors == 22 else [])
    return tuple(n for n in JOINT_NAMES if n in out)
