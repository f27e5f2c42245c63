"""Latency benchmarks: interleaved, pinned, side by side (harness.py). Torch-free."""
