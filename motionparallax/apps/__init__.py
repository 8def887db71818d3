"""Thin Hydra entry points: train, evaluate, infer, capture, reproduce (and the figures they draw)."""
