"""Pure-torch reference twins of every Warp kernel: same signatures, written for clarity.

They are the test oracle and the benchmark peer of the fast paths.
"""
