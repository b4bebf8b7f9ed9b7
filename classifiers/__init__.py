"""Behaviour classifiers that turn per-frame features into per-frame behaviour probabilities."""
