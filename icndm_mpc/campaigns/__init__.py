"""What the scenarios and benchmarks run: the controller registry, reference profiles, stress
and fault cases, the paper's benchmark grid and the timing jitter recorder.

The top unit of the package but for the command line: it may import every other unit, and
none imports it.
"""
