"""Sine and cosine together, fast in float32.

XLA's CPU ``sin``/``cos`` run at about 0.4 G elements/s here and dominate forward
kinematics. In float32 we use one shared Cody-Waite reduction by pi/2 and minimax
polynomials on [-pi/4, pi/4] (max error ~1e-7, i.e. float32 rounding), with an exact
custom JVP. float64 keeps ``jnp.sin``/``jnp.cos`` so results match a NumPy oracle to
1e-15.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_TWO_OVER_PI = np.float32(2.0 / np.pi)
# pi/2 split in three float32 parts so that k * part is exact for |k| < 2**11.
_PIO2_1 = np.float32(1.5703125)
_PIO2_2 = np.float32(4.837512969970703125e-4)
_PIO2_3 = np.float32(7.54978995489188216e-8)
_S1, _S2, _S3 = np.float32(-1.6666654611e-1), np.float32(8.3321608736e-3), np.float32(-1.9515295891e-4)
_C1, _C2, _C3 = np.float32(4.166664568298827e-2), np.float32(-1.388731625493765e-3), np.float32(2.443315711809948e-5)


def _sincos_f32(x):
    k = jnp.floor(x * _TWO_OVER_PI + np.float32(0.5))
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    r2 = r * r
    s = r + r * r2 * (_S1 + r2 * (_S2 + r2 * _S3))
    c = np.float32(1.0) - np.float32(0.5) * r2 + r2 * r2 * (_C1 + r2 * (_C2 + r2 * _C3))
    ki = k.astype(jnp.int32)
    swap = (ki & 1) == 1
    sn = jnp.where(swap, c, s)
    cn = jnp.where(swap, s, c)
    sn = jnp.where((ki & 2) == 2, -sn, sn)
    cn = jnp.where(((ki + 1) & 2) == 2, -cn, cn)
    return sn, cn


@jax.custom_jvp
def sincos(x):
    """``(sin(x), cos(x))``, elementwise, any shape; float32 uses the fast path."""
    if x.dtype == jnp.float32:
        return _sincos_f32(x)
    return jnp.sin(x), jnp.cos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


# atan on [0, tan(pi/8)] (Cephes atanf minimax coefficients; error ~1e-7, float32 rounding)
_A1, _A2, _A3, _A4 = (np.float32(8.05374449538e-2), np.float32(-1.38776856032e-1), np.float32(1.99777106478e-1),
                      np.float32(-3.33329491539e-1))
_TAN_PI_8 = np.float32(0.41421356237)
_PI, _PI_2, _PI_4 = np.float32(np.pi), np.float32(np.pi / 2), np.float32(np.pi / 4)


def _atan2_f32(y, x):
    ax, ay = jnp.abs(x), jnp.abs(y)
    mx, mn = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = mn / jnp.where(mx > 0, mx, np.float32(1.0))  # in [0, 1]; atan2(0, 0) = 0
    big = t > _TAN_PI_8
    z = jnp.where(big, (t - np.float32(1.0)) / (t + np.float32(1.0)), t)
    z2 = z * z
    r = (((_A1 * z2 + _A2) * z2 + _A3) * z2 + _A4) * z2 * z + z
    r = jnp.where(big, r + _PI_4, r)
    r = jnp.where(ay > ax, _PI_2 - r, r)
    r = jnp.where(x < 0, _PI - r, r)
    return jnp.where(y < 0, -r, r)


@jax.custom_jvp
def atan2(y, x):
    """``arctan2(y, x)`` elementwise; float32 uses a polynomial (XLA's runs at ~80 M/s here)."""
    if y.dtype == jnp.float32 and x.dtype == jnp.float32:
        return _atan2_f32(y, x)
    return jnp.arctan2(y, x)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    safe = jnp.where(r2 > 0, r2, 1.0)
    return atan2(y, x), jnp.where(r2 > 0, (x * dy - y * dx) / safe, 0.0)


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` whose derivative at ``x <= 0`` is 0, not ``inf`` (which a
    ``jnp.where`` or a clip downstream turns into NaN gradients: ``0 * inf``)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def arccos(c):
    """``arccos(c)`` for ``c`` in [-1, 1], through ``atan2`` (float32: the fast path)."""
    return atan2(safe_sqrt((1 - c) * (1 + c)), c)


def wrap_angle(a):
    """``a`` wrapped to (-pi, pi], without trigonometry."""
    two_pi = 2 * np.pi
    return a - two_pi * jnp.ceil((a - np.pi) / two_pi)
