"""Map a per-episode function over a batch of episodes in chunks: a `lax.map` over groups of a few dozen episodes,
each group under `jax.vmap` (or one batch-minor filter).

On XLA:CPU a `lax.scan` over an episode's frames runs several times faster while its per-step state is small:
past about 50 episodes of the switching filter's state the posterior's rate fell from about 1.3 M to 0.4 M
steps/s on one core, whatever the number of frames (`benchmarks/RESULTS.md`, 2026-12-18). Taking a few dozen
episodes at a time and looping over the groups keeps every scan in the fast regime at any batch size.

Chunks are strided within each device's block: with ``n`` chunks, chunk ``i`` holds episodes ``i, i + n,
i + 2n, ...`` of every block, so a batch sharded in contiguous blocks over ``D`` devices along its episode axis
splits every chunk evenly over the devices, no episode moves, and each device vectorises ``chunk / D``
episodes. The results are those of ``jax.vmap(fn)(batch)`` in the same order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hybrid.core._checks import is_traced

EPISODES_PER_DEVICE = 32
"""Episodes one device vectorises at a time in a posterior or an IMM filter (`episode_chunk`)."""

PATH_EPISODES_PER_DEVICE = 128
"""Episodes one device takes at a time in the switching emission's supervised objective (Kalman filters along the
labels, value and gradient), whose per-step state is a quarter of the IMM filter's: 0.4 to 0.5 M steps/s at
128 or 148 a chunk on one core, 0.16 at 222 and 0.13 at 444 in one (2026-12-18)."""


def batch_devices(tree) -> int:
    """The number of devices the leaves of ``tree`` are spread over (1 for numpy or tracers)."""
    counts = [len(leaf.sharding.device_set) for leaf in jax.tree_util.tree_leaves(tree)
              if isinstance(leaf, jax.Array) and not is_traced(leaf)]
    return max(counts, default=1)


def episode_chunk(tree, per_device: int = EPISODES_PER_DEVICE) -> tuple[int, int]:
    """``(chunk, blocks)`` for `map_chunks` of the batch ``tree``: ``per_device`` episodes from each of the
    ``blocks`` devices it spans."""
    blocks = batch_devices(tree)
    return per_device * blocks, blocks


def map_episodes(fn, batch, chunk: int, blocks: int = 1):
    """``jax.vmap(fn)(batch)``, computed ``chunk`` episodes at a time (module docstring).

    Args:
        fn: a function of one episode (a pytree whose leaves lose the leading axis) returning a pytree.
        batch: a pytree whose leaves share the leading episode axis ``[E, ...]``.
        chunk: episodes per `jax.vmap` (a Python int >= 1); ``E <= chunk`` is one plain `jax.vmap`.
        blocks: the number of devices the batch is sharded over, as for `map_chunks`.
    """
    return map_chunks(jax.vmap(fn), batch, chunk, blocks)


def map_chunks(fn, batch, chunk: int, blocks: int = 1):
    """``fn(batch)`` for a function ``fn`` of a batch of episodes that returns per-episode results (leading axis
    ``[E]`` on every leaf), computed on ``chunk`` episodes at a time (module docstring); ``E <= chunk`` is one call.

    ``blocks``: the number of devices the batch is sharded over in contiguous blocks along its episode axis. Each
    chunk then takes ``chunk / blocks`` episodes from every block, so that no episode changes device; a block's
    last chunk is filled with copies of its last episode, whose results are dropped. With ``E`` or ``chunk`` not a
    multiple of ``blocks`` the batch is taken as one block (same results, the data move between devices).
    """
    for name, value in (("chunk", chunk), ("blocks", blocks)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    leaves = jax.tree_util.tree_leaves(batch)
    if not leaves:
        raise ValueError("batch holds no arrays")
    n_episodes = leaves[0].shape[0]
    if any(leaf.shape[:1] != (n_episodes,) for leaf in leaves):
        raise ValueError(f"every leaf of batch must have the leading episode axis of {n_episodes}, got "
                         f"{sorted({tuple(leaf.shape[:1]) for leaf in leaves})}")
    if n_episodes <= chunk:
        return fn(batch)
    if n_episodes % blocks or chunk % blocks:
        blocks = 1
    per_block, per_chunk = n_episodes // blocks, chunk // blocks
    n_chunks = -(-per_block // per_chunk)
    fill = n_chunks * per_chunk - per_block

    def split(a):  # [E, ...] -> [n_chunks, chunk, ...]; chunk i holds episodes i, i + n_chunks, ... of each block
        a = a.reshape(blocks, per_block, *a.shape[1:])
        if fill:
            a = jnp.concatenate([a, jnp.repeat(a[:, -1:], fill, axis=1)], axis=1)
        a = a.reshape(blocks, per_chunk, n_chunks, *a.shape[2:])
        return jnp.moveaxis(a, 2, 0).reshape(n_chunks, chunk, *a.shape[3:])

    def join(a):
        a = jnp.moveaxis(a.reshape(n_chunks, blocks, per_chunk, *a.shape[2:]), 0, 2)
        return a.reshape(blocks, per_chunk * n_chunks, *a.shape[3:])[:, :per_block].reshape(n_episodes,
                                                                                           *a.shape[3:])

    out = jax.lax.map(fn, jax.tree_util.tree_map(split, batch))
    return jax.tree_util.tree_map(join, out)


__all__ = [
    "EPISODES_PER_DEVICE",
    "PATH_EPISODES_PER_DEVICE",
    "batch_devices",
    "episode_chunk",
    "map_chunks",
    "map_episodes",
]
