"""The spectral path's transform (a shape's type-1 NUFFT, one a feature) by finufft, as the
service runs it (one thread a shape, shapes side by side) and with its own threads, against
the project's OpenCL device summing the same coefficients directly (``bench/nudft.cl``: one
work-item a kept mode, a loop over the elements). Same shapes, same grid (that of a database
of such surfaces at ``--fraction`` of its diagonal), same run; the direct sums are also
the float64 reference finufft's error is measured against. Up to ``--spread-max`` faces, a
whole Gaussian gridding whose spreading is one exact pair sum on the device
(``spread_by_pair_kernels``), and what that spreading would cost at least, truncated to the
Gaussian's 12 points an axis, at the rate it ran (``--pair-ns`` before one has run). Then the product a matrix ends
with, a Gram block V V^T, by numpy's BLAS and by the device (``bench/gram.cl``, a tiled
product), same data.

    python bench/transforms.py
    python bench/transforms.py --subdivisions 3 4 5
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import results_file  # noqa: E402
from database import sphere  # noqa: E402
from timing import seconds  # noqa: E402

from service.compute import spectral  # noqa: E402
from service.compute.device import Device  # noqa: E402
from service.domain.metrics import bind_matrix  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subdivisions", type=int, nargs="*", default=[4, 5])
    ap.add_argument("--fraction", type=float, default=0.05)
    ap.add_argument("--set", type=int, default=50, help="surfaces whose box makes the grid")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pair-ns", type=float, default=1.3, help="ns an evaluation, until a gridding has run")
    ap.add_argument("--spread-max", type=int, default=5120, help="faces up to which the gridding runs")
    ap.add_argument("--product-rows", type=int, nargs="*", default=[256, 1024], help="of the Gram blocks timed")
    ap.add_argument("--length", type=int, default=100_206, help="numbers a vector (a database's of 20,480 faces)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import finufft
    import pyopencl as cl

    device = Device()
    source = (Path(__file__).resolve().parent / "nudft.cl").read_text()
    rows = []
    rate = args.pair_ns * 1e-9  # until a gridding is measured
    print(
        f"{'faces':>7} {'modes':>6} {'kept':>7} {'finufft 1 thread':>17} {'2 at once':>10} {'finufft threads':>16} "
        f"{'OpenCL direct':>14} {'direct / finufft':>17} {'finufft error':>14} {'spread at least':>16}"
    )
    for sub in args.subdivisions:
        shapes = [from_arrays(*sphere(k, sub)) for k in range(args.set)]
        bound = bind_matrix({"lengthscale": 1.0, "precision": "double"}, [(s.kind, s.dim) for s in shapes])
        lo, hi = spectral.set_box(shapes, 3)
        ls = args.fraction * float(np.linalg.norm(hi - lo))
        bound = bind_matrix({"lengthscale": ls, "precision": "double"}, [(s.kind, s.dim) for s in shapes])
        grid = spectral.grid_for(shapes, bound)
        term = bound.plan(shapes[0]).terms[0]
        points, phi = term.elements.points, spectral.FEATURES[term.kernel.pairing](term.elements.attrs)
        F, n, K = phi.shape[1], len(points), len(grid.kept)

        one = spectral.Transforms(grid)
        by_finufft = one(points, phi.T)
        one_s = seconds(lambda: one(points, phi.T), args.repeats, warm=False)
        two = [(str(i), "") for i in range(2)]
        pair_s = seconds(lambda: spectral.spectra(lambda i: bound.plan(shapes[i]), two, grid), 3, warm=False)

        threaded = finufft.Plan(1, (grid.modes,) * 3, n_trans=F, eps=grid.tolerance, isign=1)
        origin = 0.5 * (points.min(axis=0) + points.max(axis=0))
        x = (2 * math.pi / grid.period) * (points - origin)
        c = np.ascontiguousarray(phi.T, dtype=np.complex128)

        def by_threads():
            threaded.setpts(*(np.ascontiguousarray(x[:, a]) for a in range(3)))
            return threaded.execute(c)

        threads_s = seconds(by_threads, args.repeats, warm=False)

        program = cl.Program(device.context, source).build(options=f"-DFEATURES={F} -DDIM=3")
        kernel = cl.Kernel(program, "nudft")
        freq = np.ascontiguousarray(spectral.frequencies(grid).T)
        mf = cl.mem_flags
        buffers = [
            cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a, np.float64))
            for a in (x.T, phi.T, freq)
        ]
        out = np.empty((F, 2, K))
        out_b = cl.Buffer(device.context, mf.WRITE_ONLY, out.nbytes)
        kernel.set_args(np.int32(n), np.int32(K), *buffers, out_b)
        local = 64
        size = (K + local - 1) // local * local

        def by_device():
            cl.enqueue_nd_range_kernel(device.queue, kernel, (size,), (local,))
            cl.enqueue_copy(device.queue, out, out_b)
            device.queue.finish()

        by_device()
        device_s = seconds(by_device, max(1, args.repeats // 2), warm=False)
        phase = spectral._phases(spectral.frequencies(grid), grid, origin)
        direct = (out[:, 0] + 1j * out[:, 1]) * phase
        error = float(np.linalg.norm(by_finufft - direct) / np.linalg.norm(direct))
        gridded = {}
        if n <= args.spread_max:
            cube, gridding_s, fft_s = spread_by_pair_kernels(device, x, phi, grid.modes)
            kept = cube.reshape(F, -1)[:, grid.kept] * phase
            gridded = {
                "gridding_spread_s": gridding_s,
                "gridding_fft_s": fft_s,
                "gridding_relative_error": float(np.linalg.norm(kept - direct) / np.linalg.norm(direct)),
                "gridding_evaluations": (2 * grid.modes) ** 3 * n,
            }
            rate = gridding_s / gridded["gridding_evaluations"]
        # a spreading that skipped every grid point beyond the Gaussian's 12 (it does not:
        # the pair sum's blocks are coarser) would still cost n 12^3 evaluations at this rate
        spread_s = n * 12**3 * rate
        row = {
            "faces": n,
            "modes": grid.modes,
            "kept": K,
            "features": F,
            "lengthscale": ls,
            "finufft_one_thread_s": one_s,
            "finufft_two_shapes_at_once_s": pair_s,
            "finufft_threads_s": threads_s,
            "opencl_direct_s": device_s,
            "direct_over_finufft": device_s / one_s,
            "finufft_relative_error": error,
            "spread_width": 12,
            "spread_at_least_s": spread_s,
            "rate_s_an_evaluation": rate,
            **gridded,
        }
        rows.append(row)
        print(
            f"{n:>7} {grid.modes:>6} {K:>7} {1e3 * one_s:>14.1f} ms {1e3 * pair_s / 2:>7.1f} ms "
            f"{1e3 * threads_s:>13.1f} ms {1e3 * device_s:>11.1f} ms {device_s / one_s:>17.1f} {error:>14.1e} "
            f"{1e3 * spread_s:>13.1f} ms",
            flush=True,
        )
        if gridded:
            print(
                f"{'':>7} Gaussian gridding by the pair kernels: spread {gridded['gridding_spread_s']:.2f} s "
                f"({gridded['gridding_evaluations']:.3g} evaluations, "
                f"{1e9 * gridded['gridding_spread_s'] / gridded['gridding_evaluations']:.2f} ns each), "
                f"FFT and deconvolution {1e3 * gridded['gridding_fft_s']:.0f} ms, "
                f"error {gridded['gridding_relative_error']:.1e}",
                flush=True,
            )
    products = [product(device, m, args.length, args.repeats) for m in args.product_rows]
    results_file.write("transforms", {"rows": rows, "pair_ns": args.pair_ns, "products": products}, args.json, device)


def spread_by_pair_kernels(device, x: np.ndarray, phi: np.ndarray, modes: int) -> tuple[np.ndarray, float, float]:
    """The type-1 transform (F, N, N, N) of points ``x`` (n, 3) in radians within [-pi, pi)
    with strengths ``phi`` (n, F) by Gaussian gridding (Greengard and Lee 2004) whose
    spreading is the project's pair kernels: the field sum_j g(xi - x_j) phi_j on a grid
    oversampled twice (M = 2N an axis) is the gradient of a pair sum with respect to the
    grid's attributes (``Device.pair_sums``, summed exactly, every element against every
    grid point: a truncated sum would skip far blocks, not their cost's order), g a
    Gaussian of variance 2 tau (tau for 12 points of spread at upsampling 2, their
    tolerance about 1e-12); then one FFT and the Gaussian's deconvolution.
    Returns (coefficients, spreading seconds, FFT and deconvolution seconds)."""
    from service.domain.metrics import KernelSpec

    N, M, spread = modes, 2 * modes, 12
    h = 2 * math.pi / M
    tau = spread * math.pi / (N * N * 2 * 1.5)
    shifts = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    reach = spread * h
    images, strengths = [], []
    for s in shifts:  # the periodic images near the boundary
        near = np.all((s == 0) | ((s > 0) & (x < -math.pi + reach)) | ((s < 0) & (x > math.pi - reach)), axis=1)
        images.append(x[near] + 2 * math.pi * s)
        strengths.append(phi[near])
    sources = np.concatenate([np.concatenate(images), np.concatenate(strengths)], axis=1).T
    axis = -math.pi + h * np.arange(M)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    targets = np.concatenate([grid, np.ones((len(grid), phi.shape[1]))], axis=1).T
    spec = KernelSpec(3, phi.shape[1], "gaussian", (math.sqrt(2 * tau),), "dot", double=True)
    kernel = device.kernel(spec)
    t = time.perf_counter()
    packed = device.pack([np.ascontiguousarray(targets), np.ascontiguousarray(sources)], kernel)
    sums = device.pair_sums(kernel, packed, np.array([[0, 1]]), with_grad=True)
    spread_s = time.perf_counter() - t
    field = sums.grads[0][:, 3:].T.reshape(phi.shape[1], M, M, M)  # (F, M, M, M) on the grid
    t = time.perf_counter()
    # sum_l f(xi_l) e^{+i k xi_l}: an inverse FFT times M^3, xi_l = -pi + l h (the phase of -pi)
    f_hat = np.fft.ifftn(field, axes=(1, 2, 3)) * M**3
    k = np.arange(-(N // 2), N // 2 + 1)
    f_hat = f_hat[:, k % M][:, :, k % M][:, :, :, k % M]
    phase = np.exp(-1j * math.pi * k)
    k2 = k[:, None, None] ** 2 + k[None, :, None] ** 2 + k[None, None, :] ** 2
    scale = (h**3) * np.exp(k2 * tau) / (4 * math.pi * tau) ** 1.5
    out = f_hat * (phase[:, None, None] * phase[None, :, None] * phase[None, None, :]) * scale
    return out, spread_s, time.perf_counter() - t


def product(device, m: int, p: int, repeats: int) -> dict:
    """A square Gram block V V^T of m random vectors of p numbers (a database's rows) by
    numpy's BLAS and by ``bench/gram.cl`` on the device, same data."""
    import pyopencl as cl

    rng = np.random.default_rng(m)
    V = rng.standard_normal((m, p))
    blas_s = seconds(lambda: V @ V.T, repeats, warm=False)
    want = V @ V.T
    tile = 16
    program = cl.Program(device.context, (Path(__file__).resolve().parent / "gram.cl").read_text())
    kernel = cl.Kernel(program.build(options=f"-DTILE={tile}"), "gram")
    mf = cl.mem_flags
    vb = cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=V)
    out = np.empty((m, m))
    ob = cl.Buffer(device.context, mf.WRITE_ONLY, out.nbytes)
    kernel.set_args(np.int32(m), np.int32(m), np.int32(p), vb, vb, ob)
    size = (m + tile - 1) // tile * tile

    def on_device():
        cl.enqueue_nd_range_kernel(device.queue, kernel, (size, size), (tile, tile))
        cl.enqueue_copy(device.queue, out, ob)
        device.queue.finish()

    on_device()
    device_s = seconds(on_device, max(1, repeats // 2), warm=False)
    deviation = float(np.abs(out - want).max() / np.abs(want).max())
    flops = 2.0 * m * m * p
    print(
        f"product {m} x {m} of {p}: BLAS {1e3 * blas_s:.1f} ms ({flops / blas_s / 1e9:.1f} GFLOP/s), "
        f"device {1e3 * device_s:.1f} ms ({flops / device_s / 1e9:.1f} GFLOP/s), {device_s / blas_s:.1f}x; "
        f"deviation {deviation:.1e}",
        flush=True,
    )
    return {"rows": m, "length": p, "blas_s": blas_s, "device_s": device_s, "deviation": deviation}


if __name__ == "__main__":
    main()
