"""MNIST domain: classification as a one-step task (digits 5–9 train, 0–4 test)."""
