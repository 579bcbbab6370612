"""Observations to states: factor graphs, filters, smoothers, marginals, metrics.

Reads `frontend`'s observation types; no video, no files.
"""
