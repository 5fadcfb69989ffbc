"""Benchmark scripts (run as scripts); loadgen is also used by the reliability tests."""
