"""Parking: mapping spots and measuring car-to-spot distances (`skygraph park`, `simulate parking`)."""
