"""Counter-based random numbers for the simulator's time loop: Threefry-2x32 written out in ``jax.numpy``.

``jax.random`` hashes with Threefry-2x32 too, but on a CPU it lowers the hash to a rolled loop of small kernels,
which costs more than the rest of a simulator step. The same hash written out here is plain elementwise integer
arithmetic that XLA fuses and vectorises. A draw is a pure function of a key (two uint32 words,
``jax.random.key_data`` of a ``jax.random`` key) and two counters, so every number an episode uses is addressed by
(its key, the frame, the stream within the frame): independent of batching, devices and order.

Word ``j`` of a frame is the first output word of the hash of the counter (frame, j). The hash's second word is
left unused on purpose: an array that interleaves both words is a gather of two outputs of one computation,
which XLA:CPU evaluates element by element without vectorising (benchmarks/RESULTS.md).

Conversions: 23 random mantissa bits give a uniform in [0, 1) (as ``jax.random.uniform``); a normal is
``sqrt(2) erfinv(2u - 1)`` (as ``jax.random.normal``), with the inverse error function as Giles' single-precision
polynomials written in ``jax.numpy`` (``lax.erf_inv`` calls a scalar ``log1p`` on a CPU, which does not
vectorise); a Gumbel is ``-log(-log u)`` (``u`` floored at the smallest normal float).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotate_left(x, bits: int):
    return (x << np.uint32(bits)) | (x >> np.uint32(32 - bits))


def threefry2x32(key0, key1, count0, count1):
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011), elementwise on broadcastable uint32 arrays.

    The same function as ``jax.extend.random.threefry_2x32``: ``(key0, key1)`` is the key, ``(count0, count1)``
    the counter; returns two uint32 arrays of random bits.
    """
    key0, key1 = jnp.asarray(key0, jnp.uint32), jnp.asarray(key1, jnp.uint32)
    ks = (key0, key1, key0 ^ key1 ^ _PARITY)
    x0 = jnp.asarray(count0, jnp.uint32) + ks[0]
    x1 = jnp.asarray(count1, jnp.uint32) + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = _rotate_left(x1, r) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def random_words(key_words, frame, n: int, first: int = 0):
    """``[..., n]`` uint32 random words ``first ... first + n - 1`` of frame(s) ``frame`` under key ``key_words``.

    Args:
        key_words: ``[..., 2]`` uint32 key (broadcast against ``frame``).
        frame: int array ``[...]``, the frame (or any first counter).
        n: number of words; ``first``: index of the first.

    Word ``j`` of a frame depends only on the key, the frame and ``j``: the first word of the hash of the counter
    ``(frame, j)``.
    """
    key_words = jnp.asarray(key_words, jnp.uint32)
    frame = jnp.asarray(frame, jnp.uint32)[..., None]
    streams = jnp.arange(first, first + n, dtype=jnp.uint32)
    word, _ = threefry2x32(key_words[..., 0:1], key_words[..., 1:2], frame, streams)
    return word


def uniform(words, dtype=jnp.float32):
    """Uniform in [0, 1) from uint32 ``words`` (the top 23 bits become the mantissa)."""
    mantissa = (words >> np.uint32(9)) | np.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(mantissa, jnp.float32).astype(dtype) - 1.0


# Giles (2010), "Approximating the erfinv function", single precision: two polynomials in w = -log(1 - x^2).
_ERFINV_CENTRAL = (2.81022636e-08, 3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
                   -0.00125372503, -0.00417768164, 0.246640727, 1.50140941)
_ERFINV_TAIL = (-0.000200214257, 0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773, -0.0076224613,
                0.00943887047, 1.00167406, 2.83297682)


def _polynomial(coefficients, t):
    value = jnp.full_like(t, coefficients[0])
    for c in coefficients[1:]:
        value = value * t + np.float32(c)
    return value


def erfinv(x):
    """Inverse error function of float32 ``x`` in (-1, 1), elementwise: Giles' polynomials, the ones
    ``jax.lax.erf_inv`` uses, with ``log`` instead of a scalar ``log1p``. ``1 - x^2`` is formed as
    ``(1 - x)(1 + x)``, which does not cancel where ``|x|`` nears 1: within 3e-7 (relative) of float64 scipy,
    where ``lax.erf_inv`` is within 6e-6."""
    w = -jnp.log((1.0 - x) * (1.0 + x))
    central = _polynomial(_ERFINV_CENTRAL, w - 2.5)
    tail = _polynomial(_ERFINV_TAIL, jnp.sqrt(w) - 3.0)
    return jnp.where(w < 5.0, central, tail) * x


def normal(words, dtype=jnp.float32):
    """Standard normal from uint32 ``words``: ``sqrt(2) erfinv(2u - 1)``, as ``jax.random.normal``."""
    lowest = np.nextafter(np.float32(-1.0), np.float32(0.0))
    centred = jnp.maximum(2.0 * uniform(words, jnp.float32) - 1.0, lowest)
    return (np.float32(np.sqrt(2.0)) * erfinv(centred)).astype(dtype)


def gumbel(words, dtype=jnp.float32):
    """Standard Gumbel from uint32 ``words``: ``argmax(logits + gumbel)`` is a categorical draw."""
    u = jnp.maximum(uniform(words, jnp.float32), np.finfo(np.float32).tiny)
    return (-jnp.log(-jnp.log(u))).astype(dtype)
