"""Benchmarks: each prints a table on stdout and writes JSON under bench/results/."""
