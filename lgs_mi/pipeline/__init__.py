"""Pipelines over the stages: ``decompose`` (stage 1 → mesh → stage 2 → stage 3, resumable) and ``layers`` (the
layers, their meshes and their evaluation)."""
