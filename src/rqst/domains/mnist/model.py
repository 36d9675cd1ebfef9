"""The MNIST generative model: a query is one image, parametrised by its VAE latent z."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from rqst.errors import ConfigError, RqstError
from rqst.generative.base import GenerativeModel, QueryTrajectory
from rqst.generative.vae import Vae


class ShootingUnsupportedError(RqstError, ValueError):
    """λ = ∞ (shooting) was asked of a model whose queries have no dynamics to shoot through."""


class MnistModel(GenerativeModel):
    """One-step queries through a fitted VAE (SPEC.md, Domain 2).

    The free variable of a query is one latent z ∈ R^8, started from N(0, init_scale² I).
    The user is shown the image decode(z); the reward model's input and the novelty
    embedding are the latent of *that image*, encode(decode(z)), not z itself. Every
    reward-model input in this domain is then the encoder's output on an image (real
    images in D and in the evaluation set, decoded images in queries), so the ensemble is
    trained and scored in one space, and the feature stored with a query is exactly the
    one the kNN user classifies. The price is a decoder and encoder pass inside every
    synthesis step.

    log p(τ) = −‖z‖², the prior term of the SPEC (log N(z; 0, I) up to a factor ½ and a
    constant; the λ values λ_u = 0.1, λ_n = 0.01 are on this scale).

    There are no actions, so λ = ∞ (shooting) would leave nothing to optimise: asking for
    it raises :class:`ShootingUnsupportedError` when the synthesiser is first traced,
    before any query is labelled. Random prior samples are the `random-states` baseline.
    """

    supports_shooting: ClassVar[bool] = False
    vae: Vae
    init_scale: float = eqx.field(static=True, default=1.0)

    @property
    def latent_dim(self) -> int:
        """Size of z (and of the reward-model features)."""
        return self.vae.latent_dim

    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " z"]:
        """A prior sample z ~ N(0, I); a one-step query's start is the query itself."""
        return jax.random.normal(key, (self.latent_dim,))

    def init_query(
        self, z0: Float[Array, " z"], length: int, shooting: bool, *, key: PRNGKeyArray
    ) -> PyTree:
        del z0
        _check(length, shooting)
        return {"z": self.init_scale * jax.random.normal(key, (1, self.latent_dim))}

    def query_trajectory(
        self, params: PyTree, z0: Float[Array, " z"], shooting: bool
    ) -> QueryTrajectory:
        del z0
        _check(params["z"].shape[0], shooting)
        z = params["z"]
        seen = jax.vmap(self.reencode)(z)
        return QueryTrajectory(
            features=seen,
            embeds=seen,
            states=z,
            log_prob=-jnp.sum(jnp.square(z)),
        )

    def reencode(self, z: Float[Array, " z"]) -> Float[Array, " z"]:
        """encode(decode(z)): the latent of the image a user is shown for z."""
        return self.vae.encode(self.vae.decode(z))

    def encode_images(self, images: Float[Array, "N D"]) -> Float[Array, "N z"]:
        """Mean latents of real images, [N, 784] in [0, 1] → [N, z]."""
        return jax.vmap(self.vae.encode)(images)

    def decode_latents(self, z: Float[Array, "N z"]) -> Float[Array, "N D"]:
        """Mean images of latents, [N, z] → [N, 784] pixel probabilities."""
        return jax.vmap(self.vae.decode)(z)


def _check(length: int, shooting: bool) -> None:
    if shooting:
        raise ShootingUnsupportedError(
            "λ = inf (shooting) has no meaning for MNIST: a query is one image with no "
            "actions or dynamics, so nothing would be left to optimise. Use a finite λ "
            "(the SPEC's defaults are λ_u = 0.1, λ_n = 0.01), or the 'random-states' "
            "baseline for unoptimised samples from the VAE prior."
        )
    if length != 1:
        raise ConfigError(
            f"MNIST queries are single images (T = 1), got a query length of {length}; "
            "set SynthesisConfig.length = 1."
        )
