"""The simulator's counter-based generator: the hash is jax's Threefry-2x32 bit for bit; the draws have the
right distributions."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32
from scipy import stats

from hybrid.counter_random import gumbel, normal, random_words, threefry2x32, uniform


def test_threefry_matches_jax_bit_for_bit():
    rng = np.random.default_rng(0)
    key = rng.integers(0, 2**32, size=2, dtype=np.uint32)
    counts = rng.integers(0, 2**32, size=(2, 1000), dtype=np.uint32)
    ours = threefry2x32(key[0], key[1], counts[0], counts[1])
    theirs = threefry_2x32(jnp.asarray(key), jnp.asarray(counts.reshape(-1)))
    np.testing.assert_array_equal(np.concatenate([np.asarray(a) for a in ours]), np.asarray(theirs))


def test_words_depend_on_key_frame_and_index_only():
    key = jax.random.key_data(jax.random.key(3))
    words = random_words(key, jnp.arange(50), 7)
    assert words.shape == (50, 7) and words.dtype == jnp.uint32
    np.testing.assert_array_equal(random_words(key, jnp.asarray(17), 7), words[17])
    np.testing.assert_array_equal(random_words(key, jnp.arange(50), 3), words[:, :3])
    np.testing.assert_array_equal(random_words(key, jnp.arange(50), 4, first=2), words[:, 2:6])
    batch = jnp.stack([key, jax.random.key_data(jax.random.key(4))])
    np.testing.assert_array_equal(random_words(batch[None], jnp.arange(50)[:, None], 7)[:, 0], words)
    other = random_words(jax.random.key_data(jax.random.key(4)), jnp.arange(50), 7)
    assert np.mean(np.asarray(other) == np.asarray(words)) < 0.01
    assert len(np.unique(np.asarray(words))) == words.size


def test_uniform_normal_and_gumbel_have_their_distributions():
    words = random_words(jax.random.key_data(jax.random.key(0)), jnp.arange(20000), 10).reshape(-1)
    u = np.asarray(uniform(words))
    assert u.min() >= 0.0 and u.max() < 1.0
    for sample, dist in ((u, stats.uniform()), (np.asarray(normal(words)), stats.norm()),
                         (np.asarray(gumbel(words)), stats.gumbel_r())):
        assert np.all(np.isfinite(sample))
        assert stats.kstest(sample, dist.cdf).pvalue > 1e-3
