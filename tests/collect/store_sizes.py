"""Frame size of the synthetic stores the collect tests build (small: the tests stay fast)."""

SMALL_STORE_HW = (12, 16)
"""(height, width) of the `small_store` fixture's synthetic episodes."""
