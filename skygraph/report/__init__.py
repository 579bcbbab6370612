"""Self-contained HTML reports of track and park output directories."""
