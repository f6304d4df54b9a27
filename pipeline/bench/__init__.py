"""Benchmarks behind ``usvs bench``: figures and ratios to targets, never pass/fail unit tests."""
