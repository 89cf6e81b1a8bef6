"""Deformable mirror model and DM node."""
