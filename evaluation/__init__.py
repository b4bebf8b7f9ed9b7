"""Metrics, keypoint regression, identity scores, reports and the synthetic benchmark world."""
