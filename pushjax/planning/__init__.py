"""Lattice planning for the pushed block: motion primitives, ``.mprim`` files, maps and jit search."""
