/*
 * A Gram block G = A B^T of shapes' coefficient vectors on the OpenCL device, in double:
 * A (m, p) and B (n, p) row-major, G (m, n). Tiles of TILE x TILE entries a work-group,
 * each work-item one entry, the shared dimension walked TILE at a time through local memory
 * (the textbook tiled product). bench/transforms.py times it against numpy's BLAS.
 * Build defines: TILE.
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

__kernel void gram(const int m, const int n, const int p, __global const double *restrict a,
                   __global const double *restrict b, __global double *restrict g)
{
    __local double ta[TILE][TILE + 1], tb[TILE][TILE + 1];
    const int li = get_local_id(0), lj = get_local_id(1);
    const int i = get_group_id(0) * TILE + li, j = get_group_id(1) * TILE + lj;
    double acc = 0.0;
    for (int k0 = 0; k0 < p; k0 += TILE) {
        /* work-item (li, lj) loads row li's and row lj's element k0 + the other index */
        const int ra = get_group_id(0) * TILE + li, rb = get_group_id(1) * TILE + li;
        ta[li][lj] = (ra < m && k0 + lj < p) ? a[(long)ra * p + k0 + lj] : 0.0;
        tb[li][lj] = (rb < n && k0 + lj < p) ? b[(long)rb * p + k0 + lj] : 0.0;
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int k = 0; k < TILE; ++k)
            acc = fma(ta[li][k], tb[lj][k], acc);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (i < m && j < n)
        g[(long)i * n + j] = acc;
}
