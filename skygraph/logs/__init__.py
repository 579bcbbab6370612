"""MCAP logs for Foxglove: the run log both products share, track's and park's channels, replay and export."""
