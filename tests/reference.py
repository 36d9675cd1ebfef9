"""Independent numpy references shared by tests."""

from __future__ import annotations

import numpy as np

from rqst.reward.ensemble import RewardEnsemble


def member_probs_np(ens: RewardEnsemble, x: np.ndarray, planning: bool = False) -> np.ndarray:
    """[m, C] member probabilities recomputed in numpy from the MLP weights (ReLU hidden);
    `planning`: those the agent's R̂ reads, the logits shifted by the fit's log-prior."""
    layers = ens.members.layers
    m = layers[0].weight.shape[0]
    h = np.broadcast_to(np.asarray(x, np.float64), (m, np.asarray(x).shape[-1]))
    for i, layer in enumerate(layers):
        h = np.einsum("moi,mi->mo", np.asarray(layer.weight, np.float64), h)
        h = h + np.asarray(layer.bias, np.float64)
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    if planning:
        h = h + np.asarray(ens.log_prior, np.float64)
    p = np.exp(h - h.max(axis=-1, keepdims=True))
    return p / p.sum(axis=-1, keepdims=True)
