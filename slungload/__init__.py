"""Shared foundations of the companion and the SITL: the pure core (the modules of this package) and the shared
I/O (`slungload.io`).

Both `companion/` and `sitl/` import this package; it imports neither, and the core never imports
`slungload.io` (slungload/README.md, docs/architecture.md).
"""
