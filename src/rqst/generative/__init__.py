"""Generative models of states: the VAE that gives images a small latent space."""
