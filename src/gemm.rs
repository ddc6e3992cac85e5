//! Single-precision matrix products on the `gemm` crate's kernels (runtime-dispatched
//! up to AVX-512), row-major, with the bounds checked once here.

/// Operand layout of [`product`].
#[derive(Clone, Copy)]
struct Layout {
    /// `a` is `m x lda` (row stride `lda >= k`), of which the first `k` columns are used.
    lda: usize,
    /// `b` is `n x k` read transposed, instead of `k x n`.
    b_transposed: bool,
    /// `dst += a * b` instead of `dst = a * b`.
    accumulate: bool,
}

/// `dst[m x n] = a[m x k] * b` (or `+=`), with `b` either `k x n` or `n x k` read
/// transposed; everything row-major. `threads` > 1 parallelises large products.
#[allow(clippy::too_many_arguments)]
fn product(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], layout: Layout, dst: &mut [f32], threads: usize) {
    let Layout { lda, b_transposed, accumulate } = layout;
    assert!(
        lda >= k && (m == 0 || a.len() >= (m - 1) * lda + k) && b.len() >= k * n && dst.len() >= m * n,
        "matrix sizes do not match"
    );
    let par =
        if threads > 1 && m * n * k > 1 << 18 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // b[k x n] row-major has (column, row) strides (1, n); b[n x k] read transposed
    // has (k, 1).
    let (b_cs, b_rs) = if b_transposed { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the assert bounds every index the kernel touches for these dimensions
    // and strides; dst does not alias a or b (it is &mut).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            // read_dst: dst = alpha * dst + beta * a * b.
            accumulate,
            a.as_ptr(),
            1,
            lda as isize,
            b.as_ptr(),
            b_cs,
            b_rs,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// `dst[m x n] = a[m x k] * b[k x n]` on blocks of wider row-major matrices (`b`'s
/// rows `ldb` apart, `dst`'s `ldd` apart; `a` packed `m x k`), writing through a
/// pointer so that threads can fill disjoint column blocks of one matrix.
///
/// # Safety
/// `dst` must be valid for writes of `m` rows of `n` floats, `ldd` apart, and nothing
/// else may access those elements during the call.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm_block_ptr(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    ldb: usize,
    dst: *mut f32,
    ldd: usize,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        a.len() >= m * k && ldb >= n && ldd >= n && (k == 0 || b.len() >= (k - 1) * ldb + n),
        "matrix blocks do not match"
    );
    let par =
        if threads > 1 && m * n * k > 1 << 18 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the assert bounds every index the kernel reads (a: m x k packed; b: k
    // rows of n at stride ldb); the caller guarantees the writes; dst does not alias
    // a or b (the caller's exclusive access).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            ldd as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            ldb as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// `dst[m x n] = a[m x k] * b[k x n]`.
pub fn sgemm(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], dst: &mut [f32], threads: usize) {
    product(m, n, k, a, b, Layout { lda: k, b_transposed: false, accumulate: false }, dst, threads)
}

/// `dst[m x n] = a[m x k] * b[n x k]^T`, on all of rayon's threads.
pub fn sgemm_nt(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], dst: &mut [f32]) {
    product(m, n, k, a, b, Layout { lda: k, b_transposed: true, accumulate: false }, dst, rayon::current_num_threads())
}

/// `dst[m x n] += a[m x k] * b[k x n]`, where `a` is a column block of a wider matrix
/// (row stride `lda`).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_acc(m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], dst: &mut [f32], threads: usize) {
    product(m, n, k, a, b, Layout { lda, b_transposed: false, accumulate: true }, dst, threads)
}

/// Rows, and dimensions of each, widened to f32 at a time by [`widened_products`]:
/// 128 x 2048 floats = 1 MiB, about L2.
pub const TILE: usize = 128;
pub const SPAN: usize = 2048;

/// Products of `queries` (`m x dim`, f32) with `n` rows stored in a narrower type:
/// `out[n x m]` (row-major, row-major by row: `out[r * m + q]`) `= rows[r] . queries[q]`.
/// `widen(r, d0, dst)` writes elements `d0 .. d0 + dst.len()` of row `r` as f32.
///
/// Each thread takes blocks of `TILE` rows and, `SPAN` dimensions at a time (small
/// enough to stay in cache), widens them, transposes them (the GEMM kernel runs about
/// half again faster on a row-major right operand) and multiplies on its own,
/// accumulating the block: the rows are read once per call whatever `m`, the widened
/// copy never goes to memory, and threads meet only at the end. A row's products do
/// not depend on which other rows are in the call, so a split of the rows (shards)
/// gives the same bits.
pub fn widened_products(
    m: usize,
    n: usize,
    dim: usize,
    queries: &[f32],
    widen: &(dyn Fn(usize, usize, &mut [f32]) + Sync),
    out: &mut [f32],
) {
    use rayon::prelude::*;
    assert!(queries.len() >= m * dim && out.len() >= n * m, "matrix sizes do not match");
    if m == 0 || n == 0 {
        return;
    }
    out[..n * m].par_chunks_mut(TILE * m).enumerate().for_each_init(
        || (vec![0f32; TILE * SPAN], vec![0f32; TILE * SPAN], vec![0f32; m * TILE]),
        |(wide, tile, part), (b, out)| {
            let (r0, rows) = (b * TILE, out.len() / m);
            let part = &mut part[..m * rows];
            part.fill(0.0);
            for d0 in (0..dim).step_by(SPAN) {
                let span = SPAN.min(dim - d0);
                let wide = &mut wide[..rows * span];
                for (i, row) in wide.chunks_exact_mut(span).enumerate() {
                    widen(r0 + i, d0, row);
                }
                let tile = &mut tile[..rows * span];
                crate::simd::transpose(wide, rows, span, tile);
                sgemm_acc(m, rows, span, &queries[d0..], dim, tile, part, 1);
            }
            crate::simd::transpose(part, m, rows, out);
        },
    );
}
