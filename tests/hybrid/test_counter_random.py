"""The simulator's counter-based generator: the hash is jax's Threefry-2x32 bit for bit, the conversions agree
with jax.random's, the draws have the right distributions."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32
from scipy import special, stats

from hybrid.sim.counter_random import erfinv, gumbel, normal, random_words, threefry2x32, uniform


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
    np.testing.assert_array_equal(random_words(key, jnp.arange(50), 4, first=3), words[:, 3:7])
    # word j of frame f: the first word of the hash of the counter (f, j)
    first, _ = threefry2x32(key[0], key[1], jnp.uint32(17), jnp.uint32(5))
    assert int(words[17, 5]) == int(first)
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


def test_erfinv_and_normal_against_float64_scipy_and_jax():
    x = np.concatenate([np.linspace(-0.999999, 0.999999, 20001, dtype=np.float32),
                        np.float32([0.0, 1e-8, -1e-6, 0.5, 0.99999994, -0.99999994])])
    exact = special.erfinv(x.astype(np.float64))
    ours = np.asarray(erfinv(jnp.asarray(x))).astype(np.float64)
    np.testing.assert_allclose(ours, exact, rtol=1e-6, atol=1e-12)  # jax.lax.erf_inv: within 6e-6 here
    key = jax.random.key(11)
    bits = jax.random.bits(key, (5000,))  # the words jax.random.normal converts
    centred = np.maximum(2.0 * np.asarray(uniform(bits)) - 1.0, np.nextafter(np.float32(-1), np.float32(0)))
    exact = np.sqrt(2.0) * special.erfinv(centred.astype(np.float64))
    np.testing.assert_allclose(np.asarray(normal(bits)), exact, rtol=1e-6, atol=1e-7)
    # jax.random.normal agrees to float32 rounding, except a few deep-tail draws where its 1 - x^2 cancels
    close = np.isclose(np.asarray(normal(bits)), np.asarray(jax.random.normal(key, (5000,))), rtol=1e-5, atol=1e-6)
    assert close.mean() > 0.998
