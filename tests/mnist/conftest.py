"""Shared MNIST fixtures: one tiny VAE fitted once per session, for every MNIST test."""

import dataclasses

import pytest

from rqst.domains.mnist.config import MNIST_ENSEMBLE, MnistConfig, default_loop_config
from rqst.domains.mnist.domain import MnistDomain
from rqst.generative.vae import VaeConfig

# A small VAE: about 10 s to fit, and latents good enough for the kNN user and learning.
TINY_VAE = VaeConfig(
    encoder_hidden=(256,), decoder_hidden=(256,), batch_size=64, n_steps=1000, steps_per_chunk=500
)
# A narrower ensemble than the SPEC's 2 × 256 with a shorter first fit: the tests compare
# query sources, not network sizes, and must stay quick.
TEST_ENSEMBLE = dataclasses.replace(MNIST_ENSEMBLE, hidden=(64, 64), n_steps=300, refit_steps=50)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("vae-cache")


@pytest.fixture(scope="session")
def domain(cache_dir):
    config = MnistConfig(vae=TINY_VAE, cache_dir=str(cache_dir))
    return MnistDomain(config, ensemble=TEST_ENSEMBLE, progress=False)


def loop_config(**overrides):
    return default_loop_config(ensemble=TEST_ENSEMBLE, **overrides)
