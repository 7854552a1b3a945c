"""Exp-throughput probe: the compute floor of the selective scan (one ``exp`` per lane and step).

Used by ``egoflow-warp bench scan`` to put the scan's time next to the time the same device
needs for just its exponentials (same ``wp.exp``, same float32 arithmetic, no memory traffic).
"""

from __future__ import annotations

import warp as wp

__all__ = ["EXPS_PER_THREAD", "exp_probe"]

wp.set_module_options({"enable_backward": False})

#: exponentials evaluated by one thread of :data:`exp_probe`
EXPS_PER_THREAD = 256


@wp.kernel
def exp_probe(x: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float32)):
    """``out[i] = sum_k sum_j exp(-x[i] * c_j * k)``: 4 independent chains of 64 exps per thread."""
    i = wp.tid()
    v = x[i]
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    for k in range(64):  # dynamic loop: the exps are not folded away
        kf = float(k)
        s0 += wp.exp(v * -0.001 * kf)
        s1 += wp.exp(v * -0.002 * kf)
        s2 += wp.exp(v * -0.003 * kf)
        s3 += wp.exp(v * -0.004 * kf)
    out[i] = s0 + s1 + s2 + s3
