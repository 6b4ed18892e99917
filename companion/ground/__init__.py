"""Ground tools: the telemetry monitor and router, recordings, and the figures of any run (`companion report`)."""
