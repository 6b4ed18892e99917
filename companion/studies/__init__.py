"""Study and development tools: the offline simulator, `companion results`, benchmarks and the demo."""
