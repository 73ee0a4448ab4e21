"""The base every unit stands on: errors, input validation, file writing, the one RK4.

Nothing here imports another unit of the package (``tests/test_layers.py`` checks it).
"""
