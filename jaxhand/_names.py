"""Joint and finger names, fixed for the whole project (files, CLI, API).

The order of ``JOINT_NAMES`` is the order of every ``q`` vector and follows the joint
order of Tables I and II of Cobos et al. (2008).
"""

from __future__ import annotations

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")

THUMB_JOINTS: tuple[str, ...] = ("tmc_abd", "tmc_flex", "mcp_flex", "ip_flex")
FINGER_JOINTS: tuple[str, ...] = ("cmc_flex", "mcp_abd", "mcp_flex", "pip_flex", "dip_flex")


def _joint_names() -> tuple[str, ...]:
    names = [f"thumb_{j}" for j in THUMB_JOINTS]
    for finger in FINGERS[1:]:
        names += [f"{finger}_{j}" for j in FINGER_JOINTS]
    return tuple(names)


JOINT_NAMES: tuple[str, ...] = _joint_names()
N_JOINTS = len(JOINT_NAMES)  # 24
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

# Slice of q belonging to each finger.
FINGER_SLICES: dict[str, slice] = {"thumb": slice(0, 4)}
for _k, _f in enumerate(FINGERS[1:]):
    FINGER_SLICES[_f] = slice(4 + 5 * _k, 9 + 5 * _k)
FINGER_OF_JOINT: tuple[int, ...] = tuple(
    FINGERS.index(name.split("_", 1)[0]) for name in JOINT_NAMES
)
N_LINKS: dict[str, int] = {"thumb": 3, "index": 4, "middle": 4, "ring": 4, "little": 4}
# Link lengths in the order of HandGeometry's leaves: thumb L1-L3, then L4-L7 per finger (Table II)
LINK_NAMES: tuple[str, ...] = tuple([f"thumb_L{i}" for i in (1, 2, 3)] +
                                    [f"{f}_L{i}" for f in FINGERS[1:] for i in (4, 5, 6, 7)])


def finger_index(finger: str) -> int:
    """Position of ``finger`` in ``FINGERS``; a clear error for an unknown name."""
    try:
        return FINGERS.index(finger)
    except ValueError:
        raise ValueError(
            f"unknown finger {finger!r}; expected one of {', '.join(FINGERS)}"
        ) from None


def joint_index(name: str) -> int:
    """Position of joint ``name`` in ``JOINT_NAMES``; a clear error for an unknown name."""
    try:
        return JOINT_INDEX[name]
    except KeyError:
        close = [n for n in JOINT_NAMES if name.split("_")[0] in n][:5]
        hint = f" (did you mean one of {', '.join(close)}?)" if close else ""
        raise ValueError(f"unknown joint name {name!r}{hint}") from None
