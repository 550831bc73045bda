"""Benchmarks of the whole stack and the bus, and the machine facts they record."""
