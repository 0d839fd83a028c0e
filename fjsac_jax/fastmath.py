"""Vectorizable ``sin``/``cos`` and ``tanh`` for the simulator's hot loop.

On the CPU, XLA lowers float64 ``sin`` and ``cos`` to scalar libm calls
(about 7–15 ns an element here, a fifth of a batched step). :func:`sincos`
computes both from one argument reduction and two polynomials: only
multiplies and adds, which XLA fuses into the step and vectorizes (about
1.8 ns an element for the pair). Accuracy in float64: within 0.5 ulp of
NumPy's ``sin``/``cos`` for |x| < 7 rad and within 1.3e-15 absolute up to
|x| = 1e6 (the simulator's state bound), which ``tests/test_dynamics.py``
checks. float32 keeps XLA's own (already polynomial) ``sin``/``cos``.

``tanh`` (the Coulomb friction of SPEC §1b, eight a step) has the same trouble: XLA's
float64 ``tanh`` is a libm call, which made the friction cost half a lossless rollout on
top of it. :func:`tanh` computes it from ``expm1(−2|x|)`` by an argument reduction on
ln 2 and a polynomial, within 3 ulp of NumPy's (``tests/test_transmission.py``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# π/2 split in three (Cody–Waite): PIO2_1 has 33 significant bits, so n·PIO2_1 is
# exact for |n| < 2^20, i.e. |x| < 1.6e6, beyond the state bound.
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050650619224932e-11
_PIO2_3 = 2.02226624879595063154e-21
# Taylor coefficients; on the reduced range |r| ≤ π/4 the first omitted terms
# (r^19/19!, r^20/20!) are below 1e-18.
_SIN = tuple((-1) ** i / math.factorial(2 * i + 1) for i in range(9))  # r, r³, …, r¹⁷
_COS = tuple((-1) ** i / math.factorial(2 * i) for i in range(10))  # 1, r², …, r¹⁸


def _horner(coefficients, r2):
    p = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        p = p * r2 + c
    return p


def _sincos64(x):
    n = jnp.round(x * (2.0 / math.pi))
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    r2 = r * r
    s = r * _horner(_SIN, r2)
    c = _horner(_COS, r2)
    quadrant = n.astype(jnp.int32) & 3
    # One select primitive each (not nested jnp.where calls, each its own traced function).
    return jax.lax.select_n(quadrant, s, c, -s, -c), jax.lax.select_n(quadrant, c, -s, -c, s)


@jax.custom_jvp
def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)`` elementwise; float64 by polynomial, other dtypes by XLA.

    Example:
        >>> s, c = sincos(jnp.array(0.5))  # doctest: +SKIP
    """
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        return _sincos64(x)
    return jnp.sin(x), jnp.cos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


_LN2_HI = 6.93147180369123816490e-01  # ln 2 in two parts (Cody–Waite): n·_LN2_HI exact for |n| < 2^20
_LN2_LO = 1.90821492927058770002e-10
# expm1(r) = r + r²/2! + … + r¹³/13! on |r| ≤ ln2/2: the first omitted term is below 2e-17 of |r|.
_EXPM1 = tuple(1.0 / math.factorial(i) for i in range(1, 14))


def _expm1_negative(a):
    """``expm1(−a)`` for 0 ≤ a ≤ 40, by multiplies and adds only."""
    y = -a
    n = jnp.round(y * (1.0 / math.log(2.0)))
    r = (y - n * _LN2_HI) - n * _LN2_LO
    p = r * _horner(_EXPM1, r)
    scale = jax.lax.bitcast_convert_type((n.astype(jnp.int64) + 1023) << 52, jnp.float64)  # 2^n
    return scale * p + (scale - 1.0)


@jax.custom_jvp
def tanh(x: jax.Array) -> jax.Array:
    """``tanh x`` elementwise; float64 by polynomial (vectorizable), other dtypes by XLA.

    Example:
        >>> tanh(jnp.array(0.5))  # doctest: +SKIP
    """
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.tanh(x)
    # tanh|x| = (1 − e) / (1 + e), e = exp(−2|x|) = 1 + m: no cancellation near 0; 1 beyond |x| = 20.
    m = _expm1_negative(jnp.minimum(2.0 * jnp.abs(x), 40.0))
    magnitude = -m / (2.0 + m)
    return jnp.where(x < 0, -magnitude, magnitude)


@tanh.defjvp
def _tanh_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    t = tanh(x)
    return t, (1.0 - t * t) * dx
