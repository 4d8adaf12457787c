"""The algorithms: pure modules, arrays in and arrays out, no bus, no files, no clock.

Nothing is set up at their import: numba's cache folder is the entry points' business
(peopleflow.jit.configure_cache, called by the CLI, the tests and the tools).
"""
