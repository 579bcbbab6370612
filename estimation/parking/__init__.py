"""Parking estimation: the spot-map smoother (smoother, graph, types), merging maps of one lot (merge), and metrics against the truth (metrics)."""
