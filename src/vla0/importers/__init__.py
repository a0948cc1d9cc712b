"""Checkpoints made elsewhere, turned into vla0 checkpoints (the authors' release)."""
