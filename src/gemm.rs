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
