"""VAE architecture (Tables 5.2 / 5.3) and the loss of eq 5.5 against hand computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from granjax.latent import (CPU_CONFIG, THESIS_CONFIG, VAE, VAEConfig, decode, encode, kl_divergence,
                            loss_terms, reconstruction_nll, reparameterize)
from granjax.latent.vae import abstract_vae, conv_kernel_init, count_params, layer_shapes


def test_layer_shapes_match_tables_5_2_and_5_3():
    model = abstract_vae(THESIS_CONFIG)
    shapes = layer_shapes(model, batch=2)
    # Table 5.2 (channels last here): (64,33,33) (128,17,17) (256,9,9) (512,5,5) (1024,3,3), μ and σ of 20
    assert shapes["encoder"] == [(2, 33, 33, 64), (2, 17, 17, 128), (2, 9, 9, 256), (2, 5, 5, 512),
                                 (2, 3, 3, 1024), (2, 20), (2, 20)]
    # Table 5.3: (512,3,3) (256,7,7) (128,15,15) (64,31,31) then the 64×64 single-channel output
    assert shapes["decoder"] == [(2, 3, 3, 512), (2, 7, 7, 256), (2, 15, 15, 128), (2, 31, 31, 64),
                                 (2, 64, 64, 1)]
    # kernels / strides / linear sizes: 4×4 s2 convs, 1024→2048→20 heads, 20→1024, 3×3 then 4×4 deconvs
    enc, dec = model.encoder, model.decoder
    assert [c.kernel.shape for c in enc.convs] == [(4, 4, 1, 64), (4, 4, 64, 128), (4, 4, 128, 256),
                                                   (4, 4, 256, 512), (4, 4, 512, 1024)]
    assert enc.hidden.kernel.shape == (1024, 2048) and enc.mu.kernel.shape == (2048, 20)
    assert enc.log_var.kernel.shape == (2048, 20) and dec.linear.kernel.shape == (20, 1024)
    assert [c.kernel.shape[:2] for c in dec.deconvs] == [(3, 3)] * 4 and dec.out.kernel.shape == (4, 4, 64, 1)


def test_cpu_sized_model_has_the_same_layout_with_smaller_widths():
    model = abstract_vae(CPU_CONFIG)
    shapes = layer_shapes(model)
    assert [s[1:3] for s in shapes["encoder"][:5]] == [(33, 33), (17, 17), (9, 9), (5, 5), (3, 3)]
    assert [s[-1] for s in shapes["encoder"][:5]] == list(CPU_CONFIG.widths)
    assert shapes["decoder"][-1] == (1, 64, 64, 1)
    full = abstract_vae(THESIS_CONFIG)
    # widths ÷ 8 → conv and hidden weights ÷ 64: parameter count 1/64 of the thesis model's up to
    # biases and the d-sized layers (μ, log σ², first decoder layer), which shrink only ÷ 8 (their
    # 13k weights are 4 % of 1/64 of the thesis model's 19.6 M), so within a factor 1.1 of 1/64
    ratio = count_params(model) / count_params(full)
    assert 1 / 64 <= ratio <= 1.1 / 64


def test_conv_kernels_are_flax_default_lecun_normal_draws():
    # conv_kernel_init draws the [4, 4, in, out] kernel as a [16·in, out] matrix (a fast
    # compile): the same values as Flax's default initializer over the 4-D shape, bit for bit
    # (same fan-in, same row-major random bits), and the statistics of LeCun normal.
    key = jax.random.key(11)
    for shape in ((4, 4, 1, 8), (3, 3, 8, 4)):
        ref = nnx.initializers.lecun_normal()(key, shape, jnp.float32)
        ours = conv_kernel_init(key, shape, jnp.float32)
        assert ours.shape == shape and ours.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))
    big = np.asarray(conv_kernel_init(key, (4, 4, 64, 64)))  # 65,536 draws, fan-in 1,024
    # variance 1 / fan-in: the sample variance of 65,536 draws has a relative standard error
    # of √(2/n) ≈ 0.6 % (less for the truncated normal), so 3 % is 5 standard errors
    assert abs(big.var() * 1024 - 1.0) < 0.03
    # truncated at 2 standard deviations of the untruncated normal (std 1/√fan-in / 0.8796)
    assert np.abs(big).max() <= 2 / 0.87962566103423978 / 32 + 1e-6


@pytest.mark.parametrize("bad", [dict(widths=(1, 2, 3)), dict(latent_dim=0), dict(hidden=-1),
                                 dict(widths=(8, 16, 32, 64, 0))])
def test_config_rejects_bad_sizes(bad):
    with pytest.raises(ValueError, match="VAEConfig"):
        VAEConfig(**bad)


def test_encode_decode_reject_bad_shapes():
    model = abstract_vae(VAEConfig(widths=(2, 2, 2, 2, 2), hidden=4, latent_dim=3))
    with pytest.raises(ValueError, match="64, 64"):
        encode(model, np.zeros((2, 32, 32)))
    with pytest.raises(ValueError, match="d = 3"):
        decode(model, np.zeros((2, 4)))


def test_reconstruction_term_equals_hand_bernoulli_log_likelihood():
    logits = jnp.array([[[2.0, -1.0], [0.0, 3.5]]])
    x = jnp.array([[[1.0, 0.0], [0.25, 1.0]]])
    p = 1 / (1 + np.exp(-np.asarray(logits)))
    xn = np.asarray(x)
    hand = -np.sum(xn * np.log(p) + (1 - xn) * np.log(1 - p))
    # float64 session: agreement to rounding of a 4-term sum
    np.testing.assert_allclose(reconstruction_nll(logits, x), [hand], rtol=1e-12)
    # large logits stay finite (the logaddexp form): −log σ(−50) = 50 + log(1 + e^−50)
    np.testing.assert_allclose(reconstruction_nll(jnp.full((1, 1, 1), -50.0), jnp.ones((1, 1, 1))), [50.0],
                               rtol=1e-12)


def test_kl_term_equals_closed_form():
    mu = jnp.array([[0.5, -1.0, 0.0]])
    log_var = jnp.array([[0.0, np.log(4.0), np.log(0.25)]])
    # KL(N(μ,σ²)‖N(0,1)) = ½(σ² + μ² − 1 − ln σ²) per axis
    hand = 0.5 * ((1 + 0.25 - 1 - 0) + (4 + 1 - 1 - np.log(4)) + (0.25 + 0 - 1 - np.log(0.25)))
    np.testing.assert_allclose(kl_divergence(mu, log_var), [hand], rtol=1e-12)
    np.testing.assert_allclose(kl_divergence(jnp.zeros((2, 5)), jnp.zeros((2, 5))), [0.0, 0.0], atol=0)


def test_reparameterisation_moments_and_gradient(key):
    mu, log_var = jnp.array([1.5, -2.0]), jnp.array([np.log(0.09), np.log(4.0)])
    z = jax.vmap(lambda k: reparameterize(mu, log_var, key=k))(jax.random.split(key, 20000))
    # CLT: standard error of the mean σ/√n ≤ 2/141 = 0.014; 4 standard errors
    np.testing.assert_allclose(z.mean(0), mu, atol=4 * 2 / np.sqrt(20000))
    # std estimate has relative standard error 1/√(2n) = 0.005; 4 of them
    np.testing.assert_allclose(z.std(0), [0.3, 2.0], rtol=4 / np.sqrt(2 * 20000))
    # dz/dμ = 1 and dz/dlog σ² = ½ σ ε exactly
    eps = jax.random.normal(key, (2,))
    g_mu = jax.grad(lambda m: reparameterize(m, log_var, key=key).sum())(mu)
    g_lv = jax.grad(lambda v: reparameterize(mu, v, key=key).sum())(log_var)
    np.testing.assert_allclose(g_mu, [1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(g_lv, 0.5 * np.exp(0.5 * np.asarray(log_var)) * np.asarray(eps), rtol=1e-12)


def test_loss_terms_assemble_eq_5_5_from_the_model(key):
    model = VAE(VAEConfig(widths=(2, 4, 4, 4, 4), hidden=8, latent_dim=3), rngs=nnx.Rngs(1))
    x = jax.random.uniform(jax.random.key(3), (3, 64, 64))

    @nnx.jit
    def both(m, x, key):
        terms = loss_terms(m, x, key=key, beta=0.5)
        mu, log_var = m.encoder(x)
        z = mu + jnp.exp(0.5 * log_var) * jax.random.normal(key, mu.shape, mu.dtype)
        return terms, reconstruction_nll(m.decoder(z), x).mean(), kl_divergence(mu, log_var).mean()

    terms, rec, kl = both(model, x, key)
    # same arithmetic in float32 parameters: identical up to float32 rounding of 4096-pixel sums
    np.testing.assert_allclose(terms["reconstruction"], rec, rtol=1e-6)
    np.testing.assert_allclose(terms["kl"], kl, rtol=1e-6)
    np.testing.assert_allclose(terms["loss"], rec + 0.5 * kl, rtol=1e-6)
