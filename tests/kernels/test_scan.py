"""Warp selective scan vs the sequential torch reference: outputs, every input gradient, edges."""

from __future__ import annotations

import math

import pytest
import torch
from egoflow_warp.kernels import selective_scan

from egoflow_warp.reference import selective_scan_ref

OPTION_SETS = {
    "plain": {},
    "all": {"D": True, "z": True, "delta_bias": True, "delta_softplus": True, "return_last_state": True},
    "D_softplus": {"D": True, "delta_softplus": True},
    "z_last": {"z": True, "return_last_state": True},
    "bias_no_softplus": {"delta_bias": True, "return_last_state": True},
}


def make_inputs(batch, dim, n_state, length, *, dtype=torch.float64, device="cpu", seed=0, opts=None, a_scale=1.0):
    """Fresh random inputs; delta around 0 so softplus(delta) spans ~(0.1, 3)."""
    opts = opts or {}
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape, scale=1.0, shift=0.0):
        return (torch.randn(*shape, generator=gen, dtype=torch.float64) * scale + shift).to(dtype=dtype, device=device)

    delta = rnd(batch, dim, length, scale=0.5)
    if not opts.get("delta_softplus"):
        delta = delta.abs() + 0.05  # a valid step without the softplus
    tensors = {
        "u": rnd(batch, dim, length),
        "delta": delta,
        "A": -(torch.rand(dim, n_state, generator=gen, dtype=torch.float64) * 2 + 0.05).to(dtype=dtype, device=device) * a_scale,
        "B": rnd(batch, n_state, length),
        "C": rnd(batch, n_state, length),
    }
    kwargs = {}
    if opts.get("D"):
        kwargs["D"] = rnd(dim)
    if opts.get("z"):
        kwargs["z"] = rnd(batch, dim, length)
    if opts.get("delta_bias"):
        kwargs["delta_bias"] = rnd(dim, scale=0.3)
    flags = {"delta_softplus": bool(opts.get("delta_softplus")), "return_last_state": bool(opts.get("return_last_state"))}
    return tensors, kwargs, flags


def run_with_grads(fn, tensors, kwargs, flags, upstream_seed=1, **extra):
    """Outputs and the gradients of a random linear functional of them w.r.t. every input tensor."""
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in {**tensors, **kwargs}.items()}
    out = fn(*(leaves[k] for k in ("u", "delta", "A", "B", "C")), **{k: leaves[k] for k in kwargs}, **flags, **extra)
    outs = out if isinstance(out, tuple) else (out,)
    gen = torch.Generator().manual_seed(upstream_seed)
    loss = sum((o * torch.randn(o.shape, generator=gen, dtype=torch.float64).to(o)).sum() for o in outs)
    grads = torch.autograd.grad(loss, list(leaves.values()))
    return [o.detach() for o in outs], dict(zip(leaves, grads))


def assert_close(actual, expected, *, rtol, atol, what):
    scale = expected.abs().max().clamp(min=1.0)
    err = (actual - expected).abs().max()
    assert torch.isfinite(actual).all(), f"{what}: non-finite values"
    assert err <= atol * scale + rtol * scale, f"{what}: max abs error {err:.3e} (scale {scale:.3e})"


# (L, N) pairs covering L in {1, 7, 64, 257, 1024} and N in {1, 16, 256}, cycling the option sets
CASES = [
    (1, 16, "all"),
    (1, 1, "plain"),
    (7, 1, "all"),
    (7, 256, "z_last"),
    (64, 16, "D_softplus"),
    (64, 256, "all"),
    (257, 1, "bias_no_softplus"),
    (257, 16, "all"),
    (1024, 16, "z_last"),
    (1024, 1, "all"),
]


#: (forward, backward) schedules: both as they are used, and mixed (the saved h_ckpt / y_pre are shared)
SCHEDULES = [("sequential", "sequential"), ("tiled", "tiled"), ("sequential", "tiled"), ("tiled", "sequential")]


@pytest.mark.parametrize("length,n_state,opt_name", CASES)
def test_matches_reference_float64(length, n_state, opt_name):
    tensors, kwargs, flags = make_inputs(2, 3, n_state, length, opts=OPTION_SETS[opt_name], seed=length * 7 + n_state)
    ref_out, ref_grads = run_with_grads(selective_scan_ref, tensors, kwargs, flags)
    # the mixed pairs only where they are cheap on CPU (the tiled kernels run as emulated lanes there)
    schedules = SCHEDULES if length <= 64 else SCHEDULES[:2]
    for forward_impl, backward_impl in schedules:
        out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, forward_impl=forward_impl,
                                    backward_impl=backward_impl)
        what = f"({forward_impl}/{backward_impl})"
        for i, (o, r) in enumerate(zip(out, ref_out)):
            assert o.shape == r.shape
            assert_close(o, r, rtol=1e-10, atol=1e-12, what=f"output {i} {what}")
        for name, r in ref_grads.items():
            assert grads[name].shape == r.shape
            assert_close(grads[name], r, rtol=1e-10, atol=1e-12, what=f"d{name} {what}")


# the tiled layout's edges: a last 32-channel tile that is part-empty (dim 33, 40), several state
# blocks (N = 300: 10 blocks of 32 states, the last part-empty; N = 65: 3), N not a multiple of the 4
# states a thread holds (N = 7, 17), L not a multiple of the 8-step chunk / 16-step window
TILED_CASES = [
    (2, 33, 7, 37, "all"),
    (1, 40, 17, 16, "z_last"),
    (1, 3, 300, 9, "all"),
    (2, 5, 65, 24, "D_softplus"),
    (1, 3, 20, 41, "bias_no_softplus"),
]


@pytest.mark.parametrize("batch,dim,n_state,length,opt_name", TILED_CASES)
def test_tiled_edges_match_reference_float64(batch, dim, n_state, length, opt_name):
    tensors, kwargs, flags = make_inputs(batch, dim, n_state, length, opts=OPTION_SETS[opt_name], seed=dim + n_state + length)
    ref_out, ref_grads = run_with_grads(selective_scan_ref, tensors, kwargs, flags)
    out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, forward_impl="tiled", backward_impl="tiled")
    for i, (o, r) in enumerate(zip(out, ref_out)):
        assert_close(o, r, rtol=1e-10, atol=1e-12, what=f"tiled output {i}")
    for name, r in ref_grads.items():
        assert_close(grads[name], r, rtol=1e-10, atol=1e-12, what=f"tiled d{name}")


@pytest.mark.parametrize("impl", ["sequential", "tiled"])
def test_float32_close_to_float64_reference(impl):
    tensors, kwargs, flags = make_inputs(2, 4, 20, 100, dtype=torch.float32, opts=OPTION_SETS["all"], seed=3)
    out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, forward_impl=impl, backward_impl=impl)
    t64 = {k: v.double() for k, v in tensors.items()}
    k64 = {k: v.double() for k, v in kwargs.items()}
    ref_out, ref_grads = run_with_grads(selective_scan_ref, t64, k64, flags)
    for o, r in zip(out, ref_out):
        assert o.dtype == torch.float32
        assert_close(o.double(), r, rtol=2e-5, atol=2e-6, what="output")
    for name, r in ref_grads.items():
        assert grads[name].dtype == torch.float32
        assert_close(grads[name].double(), r, rtol=5e-5, atol=5e-6, what=f"d{name}")


@pytest.mark.parametrize("forward_impl,backward_impl", SCHEDULES[:2])
def test_gradcheck_float64(forward_impl, backward_impl):
    tensors, kwargs, flags = make_inputs(2, 2, 3, 6, opts=OPTION_SETS["all"], seed=11)
    names = list(tensors) + list(kwargs)
    leaves = [v.clone().requires_grad_(True) for v in {**tensors, **kwargs}.values()]

    def fn(*xs):
        named = dict(zip(names, xs))
        return selective_scan(
            named["u"], named["delta"], named["A"], named["B"], named["C"],
            D=named["D"], z=named["z"], delta_bias=named["delta_bias"], **flags, forward_impl=forward_impl,
            backward_impl=backward_impl,
        )

    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("impl", ["sequential", "tiled"])
def test_hand_computed_single_state(impl):
    # N = 1, dim = 1: h1 = dt*B*u, h2 = exp(dt A) h1 + dt B u, y = C h + D u
    u = torch.tensor([[[1.0, 2.0]]], dtype=torch.float64)
    delta = torch.tensor([[[0.5, 0.25]]], dtype=torch.float64)
    A = torch.tensor([[-2.0]], dtype=torch.float64)
    B = torch.tensor([[[3.0, -1.0]]], dtype=torch.float64)
    C = torch.tensor([[[0.5, 4.0]]], dtype=torch.float64)
    D = torch.tensor([10.0], dtype=torch.float64)
    y, last = selective_scan(u, delta, A, B, C, D=D, return_last_state=True, forward_impl=impl)
    h1 = 0.5 * 3.0 * 1.0
    h2 = math.exp(0.25 * -2.0) * h1 + 0.25 * -1.0 * 2.0
    expected = torch.tensor([[[0.5 * h1 + 10.0, 4.0 * h2 + 20.0]]], dtype=torch.float64)
    torch.testing.assert_close(y, expected, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(last, torch.tensor([[[h2]]], dtype=torch.float64), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("impl", ["sequential", "tiled"])
def test_stable_long_and_very_negative_decay(impl):
    # L = 4096; dt * A down to about -3e4 (exp underflows to exactly 0) mixed with slow decays
    length, n_state = 4096, 4
    tensors, kwargs, flags = make_inputs(1, 2, n_state, length, opts=OPTION_SETS["all"], seed=5)
    tensors["A"] = torch.tensor([[-1e4, -1.0, -1e-3, -3e2], [-5e3, -1e-2, -20.0, -1e-4]], dtype=torch.float64)
    tensors["delta"] = tensors["delta"] * 4.0  # softplus(delta) up to ~10
    ref_out, ref_grads = run_with_grads(selective_scan_ref, tensors, kwargs, flags)
    out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, forward_impl=impl, backward_impl=impl)
    for o, r in zip(out, ref_out):
        assert_close(o, r, rtol=1e-9, atol=1e-11, what="output")
    for name, r in ref_grads.items():
        assert_close(grads[name], r, rtol=1e-9, atol=1e-11, what=f"d{name}")


@pytest.mark.parametrize("impl", ["sequential", "tiled"])
def test_float32_long_sequence_finite_and_accurate(impl):
    tensors, kwargs, flags = make_inputs(1, 2, 16, 4096, dtype=torch.float32, opts=OPTION_SETS["all"], seed=8, a_scale=50.0)
    out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, forward_impl=impl, backward_impl=impl)
    ref_out, ref_grads = run_with_grads(
        selective_scan_ref, {k: v.double() for k, v in tensors.items()}, {k: v.double() for k, v in kwargs.items()}, flags
    )
    for o, r in zip(out, ref_out):
        assert_close(o.double(), r, rtol=1e-5, atol=1e-6, what="output")
    for name, r in ref_grads.items():
        assert_close(grads[name].double(), r, rtol=1e-4, atol=1e-5, what=f"d{name}")


def test_non_contiguous_inputs():
    tensors, kwargs, flags = make_inputs(2, 3, 5, 9, opts=OPTION_SETS["all"], seed=4)
    u_t = tensors["u"].transpose(0, 1).contiguous().transpose(0, 1)  # same values, not contiguous
    assert not u_t.is_contiguous()
    y = selective_scan(u_t, tensors["delta"], tensors["A"], tensors["B"], tensors["C"], **kwargs, **flags)
    y_ref = selective_scan_ref(tensors["u"], tensors["delta"], tensors["A"], tensors["B"], tensors["C"], **kwargs, **flags)
    torch.testing.assert_close(y[0], y_ref[0], rtol=1e-12, atol=1e-12)


def _in_layout(t: torch.Tensor, layout: str) -> torch.Tensor:
    """The same (batch, dim, L) values in another memory layout: ``dim_major`` (plain contiguous),
    ``time_major`` (a transposed view of (batch, L, dim) memory), ``strided`` (a slice of a wider
    time-major tensor, like Mamba's ``z`` chunk of ``xz``) or ``gapped`` (every other step: neither
    axis contiguous, so the bridge copies it)."""
    if layout == "dim_major":
        return t.contiguous()
    if layout == "time_major":
        return t.transpose(1, 2).contiguous().transpose(1, 2)
    if layout == "strided":
        wide = torch.cat([t, t * 0.0 + 7.0], dim=1)  # (batch, 2 dim, L)
        return wide.transpose(1, 2).contiguous().transpose(1, 2)[:, : t.shape[1]]
    wide = torch.stack([t, t * 0.0 - 3.0], dim=-1).flatten(-2)  # (batch, dim, 2 L)
    return wide[..., ::2]


#: (u, delta, z, upstream gradient) layouts: every input layout is read by both staging mappings
LAYOUT_CASES = [
    ("dim_major", "time_major", "strided", "dim_major"),
    ("time_major", "dim_major", "dim_major", "time_major"),
    ("strided", "gapped", "time_major", "dim_major"),
]


@pytest.mark.parametrize("layouts", LAYOUT_CASES, ids=["-".join(c) for c in LAYOUT_CASES])
@pytest.mark.parametrize("impls", [("tiled", "tiled"), ("sequential", "sequential")], ids=["tiled", "sequential"])
def test_input_layouts_match_reference_float64(layouts, impls, device):
    """Outputs and every gradient whatever the memory layout of u, delta, z and dy (dim 33: a part-empty
    channel tile; L 37: a part-empty chunk and window), on each device, against the CPU reference."""
    tensors, kwargs, flags = make_inputs(2, 33, 7, 37, opts=OPTION_SETS["all"], seed=11)
    ref_out, ref_grads = run_with_grads(selective_scan_ref, tensors, kwargs, flags)
    u_layout, delta_layout, z_layout, dy_layout = layouts
    leaves = {k: v.detach().to(device).requires_grad_(True) for k, v in {**tensors, **kwargs}.items()}
    views = dict(leaves, u=_in_layout(leaves["u"], u_layout), delta=_in_layout(leaves["delta"], delta_layout),
                 z=_in_layout(leaves["z"], z_layout))
    assert views["u"].data_ptr() != 0 and (u_layout != "time_major" or views["u"].transpose(1, 2).is_contiguous())
    out = selective_scan(*(views[k] for k in ("u", "delta", "A", "B", "C")), **{k: views[k] for k in kwargs}, **flags,
                         forward_impl=impls[0], backward_impl=impls[1])
    gen = torch.Generator().manual_seed(1)  # the upstream gradient of run_with_grads, in dy's layout
    weights = [torch.randn(o.shape, generator=gen, dtype=torch.float64).to(device) for o in out]
    y = out[0] if dy_layout == "time_major" else out[0].contiguous()  # .contiguous(): a (batch, dim, L) dy
    loss = (y * weights[0]).sum() + (out[1] * weights[1]).sum()
    grads = dict(zip(leaves, torch.autograd.grad(loss, list(leaves.values()))))
    for i, (o, r) in enumerate(zip(out, ref_out)):
        assert o.device.type == device.type
        assert_close(o.detach().cpu(), r, rtol=1e-10, atol=1e-12, what=f"output {i} {layouts}")
    for name, r in ref_grads.items():
        assert_close(grads[name].cpu(), r, rtol=1e-10, atol=1e-12, what=f"d{name} {layouts}")


def _good():
    tensors, _, _ = make_inputs(2, 3, 4, 5, dtype=torch.float32)
    return tensors


@pytest.mark.parametrize(
    "name,bad",
    [
        ("u", lambda t: t["u"][0]),
        ("u", lambda t: t["u"].to(torch.int32)),
        ("delta", lambda t: t["delta"][..., :-1]),
        ("delta", lambda t: t["delta"].double()),
        ("A", lambda t: t["A"][:-1]),
        ("A", lambda t: torch.complex(t["A"], t["A"])),
        ("B", lambda t: t["B"][:, :-1]),
        ("C", lambda t: t["C"][..., :-1]),
        ("u", lambda t: t["u"].masked_fill(torch.zeros_like(t["u"], dtype=torch.bool).index_fill_(2, torch.tensor([1]), True), float("nan"))),
        ("B", lambda t: t["B"] / 0.0),
        ("u", lambda t: [1.0]),
    ],
)
def test_bad_inputs_raise(name, bad):
    t = _good()
    t[name] = bad(t)
    with pytest.raises(ValueError, match=f"^{name}"):
        selective_scan(t["u"], t["delta"], t["A"], t["B"], t["C"])


@pytest.mark.parametrize(
    "name,value",
    [("D", torch.ones(4)), ("z", torch.ones(2, 3, 4)), ("delta_bias", torch.ones(3, dtype=torch.float64)), ("D", torch.full((3,), float("inf")))],
)
def test_bad_optional_inputs_raise(name, value):
    t = _good()
    with pytest.raises(ValueError, match=f"^{name}"):
        selective_scan(t["u"], t["delta"], t["A"], t["B"], t["C"], **{name: value})


def test_empty_length_raises():
    t = _good()
    with pytest.raises(ValueError, match="^u"):
        selective_scan(t["u"][..., :0], t["delta"][..., :0], t["A"], t["B"][..., :0], t["C"][..., :0])


def test_raw_warp_entry_point_matches_torch_path():
    import warp as wp
    from egoflow_warp.kernels import selective_scan_forward
    from egoflow_warp.kernels.scan import choose_forward_impl
    from egoflow_warp.kernels.torch_bridge import to_warp

    tensors, kwargs, flags = make_inputs(2, 3, 18, 20, opts=OPTION_SETS["D_softplus"], seed=9)
    tm = {k: (v.transpose(1, 2).contiguous() if k in ("u", "delta") else v) for k, v in tensors.items()}  # time-major
    y = torch.empty_like(tm["u"])  # (batch, L, dim)
    selective_scan_forward(
        *(to_warp(tm[k]) for k in ("u", "delta", "A", "B", "C")), to_warp(y),
        D=to_warp(kwargs["D"]), delta_softplus=True,
    )
    wp.synchronize()
    y_ref = selective_scan_ref(*(tensors[k] for k in ("u", "delta", "A", "B", "C")), **kwargs, **flags)
    torch.testing.assert_close(y.transpose(1, 2), y_ref, rtol=1e-12, atol=1e-12)
    assert choose_forward_impl("cpu") == "sequential"  # CPU: one pass per lane group


def _check_cuda_against_reference(shape, dtype, seed, runs):
    """Outputs and every input gradient of ``selective_scan(**options)`` on CUDA, for each
    ``(label, options)`` of ``runs``, against the float64 torch reference."""
    batch, dim, n_state, length = shape
    tensors, kwargs, flags = make_inputs(batch, dim, n_state, length, dtype=dtype, device="cuda", opts=OPTION_SETS["all"], seed=seed)
    ref_out, ref_grads = run_with_grads(
        selective_scan_ref, {k: v.double() for k, v in tensors.items()}, {k: v.double() for k, v in kwargs.items()}, flags
    )
    tol = {"rtol": 1e-10, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-5}
    for label, options in runs:
        out, grads = run_with_grads(selective_scan, tensors, kwargs, flags, **options)
        for o, r in zip(out, ref_out):
            assert o.device.type == "cuda" and o.dtype == dtype
            assert_close(o.double(), r, what=f"{label} output", **tol)
        for name, r in ref_grads.items():
            assert_close(grads[name].double(), r, what=f"{label} d{name}", **tol)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(2, 3, 16, 64), (1, 8, 256, 80), (2, 4, 16, 2048), (3, 5, 17, 257), (2, 80, 20, 100),
                                   (2, 40, 300, 33), (1, 64, 64, 1500)])
def test_cuda_matches_reference(dtype, shape):
    # the automatic choice (tiled on CUDA), both schedules forced, and the two mixed pairs
    runs = [("auto", {})] + [(f"{f}/{b}", dict(forward_impl=f, backward_impl=b)) for f, b in SCHEDULES]
    _check_cuda_against_reference(shape, dtype, 21, runs)


@pytest.mark.cuda
def test_cuda_tiled_sums_over_state_blocks_are_deterministic():
    # 8 state blocks a (b, 32 channels): the last block to finish adds the others' partial sums (an atomic ticket);
    # in a fixed order, so two runs agree bit for bit (dD / ddelta_bias are atomic sums over the batch: close only),
    # and a block reading sums not yet visible would show up as a mismatch here or against the reference
    tensors, kwargs, flags = make_inputs(8, 256, 256, 80, dtype=torch.float32, device="cuda", opts=OPTION_SETS["all"],
                                         seed=5)
    first = run_with_grads(selective_scan, tensors, kwargs, flags)
    for _ in range(3):
        again = run_with_grads(selective_scan, tensors, kwargs, flags)
        for a, b in zip(first[0], again[0]):
            assert torch.equal(a, b)
        for name in ("u", "delta", "A", "B", "C", "z"):
            assert torch.equal(first[1][name], again[1][name]), name
    _check_cuda_against_reference((8, 256, 256, 80), torch.float32, 5, [("auto", {})])


def test_bad_impl_raises():
    t = _good()
    with pytest.raises(ValueError, match="^forward_impl"):
        selective_scan(t["u"], t["delta"], t["A"], t["B"], t["C"], forward_impl="fastest")
    with pytest.raises(ValueError, match="^backward_impl"):
        selective_scan(t["u"], t["delta"], t["A"], t["B"], t["C"], backward_impl="lanes")
    from egoflow_warp.kernels.scan import MAX_GROUPS, choose_backward_impl, choose_forward_impl, tiled_groups

    assert choose_forward_impl("cpu") == "sequential" and choose_backward_impl("cpu") == "sequential"
    # warps per tiled block: enough groups of 4 states, a power of two, at most MAX_GROUPS
    assert [tiled_groups(n) for n in (1, 4, 5, 16, 17, 32, 33, 256, 8192)] == [1, 1, 2, 4, 8, 8, 8, 8, 8]
    assert MAX_GROUPS == 8


def test_tiled_shared_memory_sizes_match_kernel_sources():
    """The launcher's shared-memory sizes are the sums of the kernels' own shared buffers of their float type."""
    import inspect
    import re

    from egoflow_warp.kernels import scan_gpu, scan_gpu_backward
    from egoflow_warp.kernels.scan import tiled_shared_bytes

    def elements(kernel, module):
        shapes = re.findall(r"wp\.tile_(?:zeros|empty)\(shape=\(([\w, ]+)\), dtype=u\.dtype", inspect.getsource(kernel.func))
        assert shapes, "no shared buffers found: the pattern no longer matches the kernel source"
        # each shape is "(N,)" or "(M, N, ...)" of named constants: the kernel's own (a factory's closure), of its
        # module or of scan_gpu
        own = inspect.getclosurevars(kernel.func).nonlocals

        def value(name):
            return int(own[name] if name in own else getattr(module, name, getattr(scan_gpu, name, None)))

        return sum(math.prod(value(n) for n in filter(None, (x.strip() for x in shape.split(",")))) for shape in shapes)

    forward = elements(scan_gpu.tiled_forward, scan_gpu)
    assert forward == scan_gpu.FORWARD_SHARED_ELEMENTS
    for groups in (1, 2, 4, 8):
        for history in scan_gpu_backward.HISTORY_STEPS_FOR_GROUPS[groups]:
            backward = elements(scan_gpu_backward.tiled_backward(groups, history), scan_gpu_backward)
            assert backward == scan_gpu_backward.backward_shared_elements(groups, history), (groups, history)
            assert tiled_shared_bytes(4, groups, history) == (4 * forward, 4 * backward)
            assert tiled_shared_bytes(8, groups, history) == (8 * forward, 8 * backward)


def test_tiled_backward_falls_back_where_its_shared_memory_does_not_fit():
    from egoflow_warp.kernels.scan import backward_history, choose_backward_impl, tiled_fits, tiled_shared_bytes

    # 8 warps: 110 / 78 / 62 KB in float32 for 16 / 8 / 4 steps of history, twice that in float64; the default
    # is the least any backward needs (8 warps, 4 steps)
    assert [tiled_shared_bytes(4, 8, h)[1] for h in (16, 8, 4)] == [112640, 79872, 63488]
    assert tiled_shared_bytes(4) == (17408, 63488) and tiled_shared_bytes(8) == (34816, 126976)
    # opt-in shared memory per block: H100 227 KB, A100 163 KB, sm_86/89 99 KB, sm_75 64 KB
    assert [backward_history(232448, 4, 8), backward_history(232448, 8, 8), backward_history(232448, 8, 4)] == [16, 16, 16]
    assert [backward_history(166912, 4, 8), backward_history(166912, 8, 8)] == [16, 8]
    assert [backward_history(101376, 4, 8), backward_history(101376, 4, 4), backward_history(101376, 8, 8)] == [8, 16, None]
    assert [backward_history(65536, 4, 8), backward_history(65536, 4, 2)] == [4, 16]
    assert tiled_fits(232448, 8) == (True, True) and tiled_fits(166912, 8) == (True, True)
    assert tiled_fits(101376, 4) == (True, True) and tiled_fits(101376, 8) == (True, False)
    assert tiled_fits(65536, 4) == (True, True) and tiled_fits(65536, 8) == (True, False)
    assert tiled_fits(40000, 4) == (True, False)
    assert choose_backward_impl("cpu", 8) == "sequential"


@pytest.mark.cuda
def test_cuda_backward_choice_follows_shared_memory():
    import warp as wp
    from egoflow_warp.kernels.scan import choose_backward_impl, tiled_fits

    limit = wp.get_device("cuda").max_shared_memory_per_block
    for itemsize in (4, 8):
        assert choose_backward_impl("cuda", itemsize) == ("tiled" if tiled_fits(limit, itemsize)[1] else "sequential")
    t = {k: v.cuda().double() for k, v in _good().items()}
    if not tiled_fits(limit, 8)[1]:
        with pytest.raises(ValueError, match="^backward_impl='tiled'"):
            selective_scan(t["u"].requires_grad_(), t["delta"], t["A"], t["B"], t["C"], backward_impl="tiled")


@pytest.mark.cuda
def test_cuda_device_mismatch_raises():
    t = _good()
    with pytest.raises(ValueError, match="^B"):
        selective_scan(t["u"].cuda(), t["delta"].cuda(), t["A"].cuda(), t["B"], t["C"].cuda())


@pytest.mark.parametrize("forward_impl,backward_impl", SCHEDULES)
def test_raw_backward_with_and_without_saved_checkpoints(forward_impl, backward_impl):
    # h_ckpt / y_pre saved by either forward == the backward's own replay of the forward; both == the reference
    from egoflow_warp.kernels import selective_scan_backward, selective_scan_forward
    from egoflow_warp.kernels.scan import WINDOW
    from egoflow_warp.kernels.torch_bridge import to_warp

    tensors, kwargs, flags = make_inputs(2, 5, 9, 41, opts=OPTION_SETS["all"], seed=44)
    seq = {k: kwargs[k].transpose(1, 2).contiguous() if k == "z" else kwargs[k] for k in kwargs}
    u, delta = (tensors[k].transpose(1, 2).contiguous() for k in ("u", "delta"))  # time-major (batch, L, dim)
    A, B, C = (tensors[k] for k in ("A", "B", "C"))
    y, dt, y_pre = torch.empty_like(u), torch.empty_like(u), torch.empty_like(u)
    ckpt = torch.full((2, -(-41 // WINDOW), 9, 5), float("nan"), dtype=torch.float64)
    opt = {k: to_warp(v) for k, v in seq.items()}
    selective_scan_forward(*(to_warp(t) for t in (u, delta, A, B, C)), to_warp(y), **opt, delta_softplus=True,
                           dt=to_warp(dt), y_pre=to_warp(y_pre), h_ckpt=to_warp(ckpt), impl=forward_impl)
    assert torch.isfinite(ckpt).all() and (ckpt[:, 0] == 0).all()  # every window start written; h[-1] = 0
    dy = torch.randn(u.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    results = []
    # with everything the forward saved, then with nothing (dt, y_pre and h_ckpt recomputed)
    for saved, saved_dt, saved_pre in ((to_warp(ckpt), to_warp(dt), to_warp(y_pre)), (None, None, None)):
        grads = [torch.empty_like(t) for t in (u, delta, A, B, C, seq["D"], seq["z"], seq["delta_bias"])]
        selective_scan_backward(
            to_warp(dy), to_warp(u), to_warp(delta), saved_dt, to_warp(A), to_warp(B), to_warp(C),
            *(to_warp(g) for g in grads[:5]), D=opt["D"], dD=to_warp(grads[5]), z=opt["z"], y_pre=saved_pre,
            dz=to_warp(grads[6]), delta_bias=opt["delta_bias"], ddelta_bias=to_warp(grads[7]), delta_softplus=True,
            impl=backward_impl, h_ckpt=saved,
        )
        results.append(grads)
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in {**tensors, **kwargs}.items()}
    y_ref = selective_scan_ref(*(leaves[k] for k in ("u", "delta", "A", "B", "C")), **{k: leaves[k] for k in kwargs},
                               delta_softplus=True)
    torch.testing.assert_close(y.transpose(1, 2), y_ref.detach(), rtol=1e-12, atol=1e-12)
    ref = torch.autograd.grad((y_ref * dy.transpose(1, 2)).sum(), [leaves[k] for k in ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")])
    names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
    for grads in results:
        for name, g, r in zip(names, grads, ref):
            g = g.transpose(1, 2) if name in ("u", "delta", "z") else g
            assert_close(g, r, rtol=1e-10, atol=1e-12, what=f"{forward_impl}/{backward_impl} d{name}")


@pytest.mark.parametrize("history", [16, 8, 4])
@pytest.mark.parametrize("dim,n_state", [(33, 9), (5, 40)], ids=["direct", "two_state_blocks"])
def test_tiled_backward_histories_match_reference_float64(history, dim, n_state):
    # every history length of the tiled backward (16: one pass a window; 8, 4: segments advanced again from the
    # checkpoint) on a part-empty channel tile and a part-filled last window, against the reference's gradients
    from egoflow_warp.kernels import selective_scan_backward, selective_scan_forward
    from egoflow_warp.kernels.torch_bridge import to_warp

    tensors, kwargs, _ = make_inputs(2, dim, n_state, 37, opts=OPTION_SETS["all"], seed=history + n_state)
    seq = {k: kwargs[k].transpose(1, 2).contiguous() if k == "z" else kwargs[k] for k in kwargs}
    u, delta = (tensors[k].transpose(1, 2).contiguous() for k in ("u", "delta"))
    A, B, C = (tensors[k] for k in ("A", "B", "C"))
    y = torch.empty_like(u)
    opt = {k: to_warp(v) for k, v in seq.items()}
    selective_scan_forward(*(to_warp(t) for t in (u, delta, A, B, C)), to_warp(y), **opt, delta_softplus=True, impl="sequential")
    dy = torch.randn(u.shape, generator=torch.Generator().manual_seed(history), dtype=torch.float64)
    dlast = torch.randn((2, dim, n_state), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    grads = [torch.empty_like(t) for t in (u, delta, A, B, C, seq["D"], seq["z"], seq["delta_bias"])]
    selective_scan_backward(
        to_warp(dy), to_warp(u), to_warp(delta), None, to_warp(A), to_warp(B), to_warp(C),
        *(to_warp(g) for g in grads[:5]), D=opt["D"], dD=to_warp(grads[5]), z=opt["z"], dz=to_warp(grads[6]),
        delta_bias=opt["delta_bias"], ddelta_bias=to_warp(grads[7]), delta_softplus=True, dlast_state=to_warp(dlast),
        impl="tiled", tiled_history=history,
    )
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in {**tensors, **kwargs}.items()}
    y_ref, last_ref = selective_scan_ref(*(leaves[k] for k in ("u", "delta", "A", "B", "C")), **{k: leaves[k] for k in kwargs},
                                         delta_softplus=True, return_last_state=True)
    names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
    ref = torch.autograd.grad((y_ref * dy.transpose(1, 2)).sum() + (last_ref * dlast).sum(), [leaves[k] for k in names])
    for name, g, r in zip(names, grads, ref):
        g = g.transpose(1, 2) if name in ("u", "delta", "z") else g
        assert_close(g, r, rtol=1e-10, atol=1e-12, what=f"history {history} d{name}")


def test_tiled_history_is_checked():
    from egoflow_warp.kernels import selective_scan_backward
    from egoflow_warp.kernels.scan import backward_history, tiled_shared_bytes
    from egoflow_warp.kernels.torch_bridge import to_warp

    # time-major sequences, (batch, L, dim), as the raw entry points take them
    t = {k: to_warp(v.transpose(1, 2).contiguous() if k in ("u", "delta") else v) for k, v in _good().items()}
    with pytest.raises(ValueError, match="^tiled_history must be one of"):
        selective_scan_backward(t["u"], t["u"], t["delta"], None, t["A"], t["B"], t["C"], t["u"], t["delta"], t["A"],
                                t["B"], t["C"], impl="tiled", tiled_history=5)
    # a history holds a window's raw staging too: small blocks keep the longer ones only
    from egoflow_warp.kernels.scan_gpu_backward import HISTORY_STEPS_FOR_GROUPS, tiled_backward

    assert HISTORY_STEPS_FOR_GROUPS == {1: (16,), 2: (16, 8), 4: (16, 8, 4), 8: (16, 8, 4)}
    with pytest.raises(ValueError, match="cannot hold a window's staging"):
        tiled_backward(1, 8)
    with pytest.raises(ValueError, match=r"^tiled_history=8: blocks of 1 warps \(N <= 4\) keep one of \(16,\)"):
        selective_scan_backward(t["u"], t["u"], t["delta"], None, t["A"], t["B"], t["C"], t["u"], t["delta"], t["A"],
                                t["B"], t["C"], impl="tiled", tiled_history=8)
    # the longest history whose block fits; None where not even the shortest does
    need = {h: tiled_shared_bytes(4, 8, h)[1] for h in (16, 8, 4)}
    assert need[16] > need[8] > need[4]
    assert [backward_history(need[h], 4, 8) for h in (16, 8, 4)] == [16, 8, 4]
    assert backward_history(need[4] - 1, 4, 8) is None and backward_history(need[16] - 1, 4, 8) == 8


@pytest.mark.parametrize("name,shape", [("u", (2, 5)), ("A", (4, 4)), ("delta", (2, 5, 4)), ("B", (2, 4, 6)),
                                        ("dy", (2, 3, 5)), ("dA", (4, 3)), ("dC", (2, 5, 4)), ("dlast_state", (2, 4, 3))])
def test_raw_backward_rejects_wrong_shapes(name, shape):
    # the kernels index without bounds checks: every array's shape is checked against u (batch, L, dim) and A (dim, N)
    from egoflow_warp.kernels import selective_scan_backward
    from egoflow_warp.kernels.torch_bridge import to_warp

    batch, length, dim, n_state = 2, 5, 3, 4
    shapes = {"dy": (batch, length, dim), "u": (batch, length, dim), "delta": (batch, length, dim), "A": (dim, n_state),
              "B": (batch, n_state, length), "C": (batch, n_state, length), "du": (batch, length, dim),
              "ddelta": (batch, length, dim), "dA": (dim, n_state), "dB": (batch, n_state, length),
              "dC": (batch, n_state, length), "dlast_state": (batch, dim, n_state)}
    shapes[name] = shape
    a = {k: to_warp(torch.rand(s, dtype=torch.float64)) for k, s in shapes.items()}
    args = [a[k] for k in ("dy", "u", "delta")] + [None] + [a[k] for k in ("A", "B", "C", "du", "ddelta", "dA", "dB", "dC")]
    with pytest.raises(ValueError, match=f"^{name}: expected"):
        selective_scan_backward(*args, dlast_state=a["dlast_state"])


def test_raw_forward_rejects_wrong_dtype_and_shape():
    from egoflow_warp.kernels import selective_scan_forward
    from egoflow_warp.kernels.torch_bridge import to_warp

    u = to_warp(torch.rand(2, 5, 3, dtype=torch.float64))
    A, B = to_warp(-torch.rand(3, 4, dtype=torch.float64)), to_warp(torch.rand(2, 4, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="^D: expected dtype float64"):
        selective_scan_forward(u, u, A, B, B, u, D=to_warp(torch.rand(3)))
    with pytest.raises(ValueError, match=r"^y: expected shape \(2, 5, 3\)"):
        selective_scan_forward(u, u, A, B, B, to_warp(torch.rand(2, 3, 5, dtype=torch.float64)))


def test_raw_entry_points_reject_wrong_checkpoint_shape():
    from egoflow_warp.kernels import selective_scan_backward, selective_scan_forward
    from egoflow_warp.kernels.scan import checkpoint_shape
    from egoflow_warp.kernels.torch_bridge import to_warp

    tensors, _, _ = make_inputs(1, 3, 4, 20, seed=5)
    u, delta = (tensors[k].transpose(1, 2).contiguous() for k in ("u", "delta"))
    A, B, C = (tensors[k] for k in ("A", "B", "C"))
    assert checkpoint_shape(1, 20, 4, 3) == (1, 2, 4, 3)
    bad = to_warp(torch.zeros(1, 1, 4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^h_ckpt: expected shape \(1, 2, 4, 3\)"):
        selective_scan_forward(*(to_warp(t) for t in (u, delta, A, B, C)), to_warp(torch.empty_like(u)), h_ckpt=bad)
    grads = [to_warp(torch.empty_like(t)) for t in (u, u, A, B, C)]
    with pytest.raises(ValueError, match="^h_ckpt"):
        selective_scan_backward(to_warp(u), *(to_warp(t) for t in (u, delta, delta, A, B, C)), *grads, h_ckpt=bad)
