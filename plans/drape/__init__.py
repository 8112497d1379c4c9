"""Drape: the fully draped ply (kinematic fishnet) and the partial-drape particle model."""
