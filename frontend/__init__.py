"""Pixels to observations: undistortion, marker detection, calibration, lines, homographies.

Pure functions and small classes over numpy arrays. No GTSAM, no files of the
user's (file formats live in `skygraph/`).
"""
