"""Paving: tracking equipment over a marker-surveyed site (`skygraph track`, `batch`, `simulate paving`), pass-count QC."""
