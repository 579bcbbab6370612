"""Simulated flights with exact truth, and loaders for recorded flights.

Not the PyPI package of the same name: `tests/test_architecture.py` checks that
`skygraph.datasets.__file__` lies in this repository.
"""
