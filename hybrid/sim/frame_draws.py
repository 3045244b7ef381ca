"""Which random word of a frame is which draw: the layout of the simulator's counter-based random numbers.

Every episode's key addresses its words by (frame, stream) (``hybrid.sim.counter_random``). Within a frame the
sensor's words come first (4 noise components and a miss draw per neighbour), then the ego's: its noise, then the
Gumbel draws of its next mode. Draws are made for a block of frames of a batch of episodes at once, in the
``[S, ..., B]`` layout the time loop reads (``vmap`` over the last axis).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from hybrid.sim import counter_random
from hybrid.sim.scenarios import MAX_NEIGHBOURS

SENSOR_WORDS = MAX_NEIGHBOURS * 5
"""Random words of a frame for the sensor; the ego's follow."""


class EgoDraws(NamedTuple):
    """One step's random draws for the ego of one episode (``[S, ..., B]`` for a block of steps of a batch).

    Attributes:
        noise: ``[n]`` standard normal, the ego's noise (steering and acceleration for a population driver).
        mode_gumbel: ``[K]`` standard Gumbel: the next mode is ``argmax(log p + gumbel)``, exactly the draw of
            ``jax.random.categorical``.
    """

    noise: jnp.ndarray
    mode_gumbel: jnp.ndarray


class SensorDraws(NamedTuple):
    """One frame's sensor draws for one episode: ``noise [M, 4]`` standard normal, ``uniform [M]`` in [0, 1)."""

    noise: jnp.ndarray
    uniform: jnp.ndarray


def block_words(key_words, frames, n: int, first: int, convert) -> jnp.ndarray:
    """``convert`` of random words ``first ... first + n - 1`` of ``frames [S]`` for keys ``key_words [B, 2]``,
    as ``[S, n, B]``.

    The episodes lie along the last axis: there every operand broadcast into XLA's fused loop is contiguous or
    constant, and the loop vectorises; with the small word axis last it does not. The time loop reads the words
    in this layout (``vmap`` over the last axis), because a transpose to ``[S, B, n]`` here is fused into the hash
    and undoes the vectorisation (benchmarks/RESULTS.md).
    """
    streams = jnp.arange(first, first + n, dtype=jnp.uint32)
    words, _ = counter_random.threefry2x32(key_words[None, None, :, 0], key_words[None, None, :, 1],
                                           frames.astype(jnp.uint32)[:, None, None], streams[None, :, None])
    return convert(words)


def ego_draws(key_words, frames, n_noise: int, n_modes: int, dtype) -> EgoDraws:
    """Ego draws ``[S, ..., B]`` of ``frames [S]`` for episodes with keys ``key_words [B, 2]``."""
    first = SENSOR_WORDS
    return EgoDraws(block_words(key_words, frames, n_noise, first, lambda w: counter_random.normal(w, dtype)),
                    block_words(key_words, frames, n_modes, first + n_noise,
                                lambda w: counter_random.gumbel(w, dtype)))


def sensor_draws(key_words, frames, dtype) -> SensorDraws:
    """Sensor draws ``[S, ..., B]`` of ``frames [S]`` for episodes with keys ``key_words [B, 2]``."""
    n_noise = 4 * MAX_NEIGHBOURS
    noise = block_words(key_words, frames, n_noise, 0, lambda w: counter_random.normal(w, dtype))
    return SensorDraws(noise.reshape(noise.shape[0], MAX_NEIGHBOURS, 4, noise.shape[-1]),
                       block_words(key_words, frames, MAX_NEIGHBOURS, n_noise,
                                   lambda w: counter_random.uniform(w, dtype)))
