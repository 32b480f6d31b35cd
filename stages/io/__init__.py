"""Small I/O helpers shared by sinks: atomic writes, hashing."""
