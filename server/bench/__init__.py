"""The benchmarks (``carillon bench ...``)."""
