"""Benchmark of the compiled core against a SciPy reference model (``cop-app bench``)."""
