"""Benchmarks (``make bench``): each ``bench/bench_<area>.py`` measures one area side by side."""
