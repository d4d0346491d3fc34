"""Benchmarks of the course: ``python -m benchmarks`` (``make bench``)."""
