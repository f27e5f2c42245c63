"""Latency benchmarks: interleaved, pinned, side by side. Torch-free. The entry point is
harness.run_bench; docs/bench.md maps the modules beside it."""
