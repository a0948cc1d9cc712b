"""Tiny random-weight VLMs and the real 3B shapes, for tests, benchmarks and the built-in default."""
