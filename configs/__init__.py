"""The shipped scenarios, installed as the package `slungload.configs` (read through importlib.resources)."""
