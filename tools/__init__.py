"""What people run around wary: the CLI, the walk readers and generators, the mocap bridge,
the evaluation harness, the demo and the benchmarks."""
