"""Datasets: the synthetic fisheye renderer, the AU-DR reader/writer and batching.

This sub-package is the disk edge of gatejax: the rest of the package is pure functions.
"""
