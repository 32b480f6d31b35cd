"""Floor 1: the contracts (Arrow schemas, typed manifests, config types, error types).

Nothing here does I/O beyond (de)serialising its own contract objects; nothing imports stages/ or pipeline/.
"""
