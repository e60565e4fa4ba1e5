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
