"""Navigator behaviours that are pure numerics (no I/O, no asyncio): the recovery behaviours."""
