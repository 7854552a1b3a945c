"""The tiled scan kernels' byte-offset addressing (``offset3``/``offset4``, ``load_at``, ``store_at``) vs numpy indexing.

The kernels read and write global memory through these helpers instead of Warp's ``x[i, j, k]`` (which
wraps negative indices on every access), so they must agree with the array's own strides for strided
views (a transposed ``(batch, dim, L)`` tensor seen as ``(batch, L, dim)``, a sliced 4-D array), in
both precisions, including the last element.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
from egoflow_warp.kernels.scan_gpu import load_at, offset3, offset4, store_at
from egoflow_warp.kernels.torch_bridge import init_warp

init_warp()  # wp.from_torch needs the runtime before the first launch


@wp.kernel
def _copy3(src: wp.array3d(dtype=wp.float64), dst: wp.array3d(dtype=wp.float64), offs: wp.array3d(dtype=wp.int64)):
    i, j, k = wp.tid()
    offs[i, j, k] = offset3(src, i, j, k)
    store_at(dst, offset3(dst, i, j, k), load_at(src, offset3(src, i, j, k)) * wp.float64(2.0))


@wp.kernel
def _copy3_f32(src: wp.array3d(dtype=wp.float32), dst: wp.array3d(dtype=wp.float32)):
    i, j, k = wp.tid()
    store_at(dst, offset3(dst, i, j, k), load_at(src, offset3(src, i, j, k)) + 1.0)


@wp.kernel
def _copy4(src: wp.array4d(dtype=wp.float64), dst: wp.array4d(dtype=wp.float64)):
    i, j, k, m = wp.tid()
    store_at(dst, offset4(dst, i, j, k, m), load_at(src, offset4(src, i, j, k, m)) - wp.float64(3.0))


def test_offset3_matches_strides_of_a_transposed_view(device):
    gen = torch.Generator().manual_seed(7)
    base = torch.randn(3, 5, 7, generator=gen, dtype=torch.float64).to(device)
    src_t = base.transpose(1, 2)  # (3, 7, 5), time axis contiguous: the layout the bridge passes
    src = wp.from_torch(src_t, dtype=wp.float64)
    dst = wp.zeros(src.shape, dtype=wp.float64, device=src.device)
    offs = wp.zeros(src.shape, dtype=wp.int64, device=src.device)
    wp.launch(_copy3, dim=src.shape, inputs=[src, dst, offs], device=src.device)
    np.testing.assert_array_equal(dst.numpy(), 2.0 * src_t.cpu().numpy())
    i, j, k = np.meshgrid(*(np.arange(n) for n in src.shape), indexing="ij")
    expected = i * src.strides[0] + j * src.strides[1] + k * src.strides[2]
    np.testing.assert_array_equal(offs.numpy(), expected)


def test_float32_and_4d_sliced_arrays(device):
    gen = torch.Generator().manual_seed(8)
    x32 = torch.randn(2, 4, 6, generator=gen).to(device).permute(2, 0, 1)  # (6, 2, 4), no axis contiguous in order
    src32 = wp.from_torch(x32, dtype=wp.float32)
    dst32 = wp.zeros(src32.shape, dtype=wp.float32, device=src32.device)
    wp.launch(_copy3_f32, dim=src32.shape, inputs=[src32, dst32], device=src32.device)
    np.testing.assert_array_equal(dst32.numpy(), x32.cpu().numpy() + 1.0)
    x4 = torch.randn(3, 4, 5, 6, generator=gen, dtype=torch.float64).to(device)[1:, ::2, :, 1:5]  # strided slice
    src4 = wp.from_torch(x4, dtype=wp.float64)
    dst4 = wp.zeros(src4.shape, dtype=wp.float64, device=src4.device)
    wp.launch(_copy4, dim=src4.shape, inputs=[src4, dst4], device=src4.device)
    np.testing.assert_array_equal(dst4.numpy(), x4.cpu().numpy() - 3.0)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 4)])
def test_last_element_is_read_exactly(shape):
    """No off-by-one: the last element's offset is the last stride-weighted index."""
    x = torch.arange(int(np.prod(shape)), dtype=torch.float64).reshape(shape)
    src = wp.from_torch(x, dtype=wp.float64)
    dst = wp.zeros(shape, dtype=wp.float64)
    offs = wp.zeros(shape, dtype=wp.int64)
    wp.launch(_copy3, dim=shape, inputs=[src, dst, offs])
    assert dst.numpy().reshape(-1)[-1] == 2.0 * (x.numel() - 1)
    assert offs.numpy().reshape(-1)[-1] == (x.numel() - 1) * 8
