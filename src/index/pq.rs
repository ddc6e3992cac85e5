//! The product quantiser: residuals coded a byte per sub-space, and the asymmetric
//! distance estimate that scores a code against a query's table.

use super::{Index, KSUB};

impl Index {
    /// Codes `x`'s residual from centre `l` into `code`.
    pub(super) fn encode(&self, x: &[f32], l: usize, residual: &mut [f32], acc: &mut [f32; KSUB], code: &mut [u8]) {
        let c = &self.coarse.centers[l * self.dim..(l + 1) * self.dim];
        residual.iter_mut().zip(x).zip(c).for_each(|((r, x), c)| *r = x - c);
        for (j, (sub, byte)) in residual.chunks_exact(self.dsub).zip(code.iter_mut()).enumerate() {
            self.sub_dots(j, sub, acc);
            let norms = &self.pq_norms[j * KSUB..(j + 1) * KSUB];
            // |r - C_k|^2 - |r|^2; lowest index on ties.
            let mut best = (0, f32::INFINITY);
            for (k, (&a, &n)) in acc.iter().zip(norms).enumerate() {
                let d = n - 2.0 * a;
                if d < best.1 {
                    best = (k, d);
                }
            }
            *byte = best.0 as u8;
        }
    }

    /// `out[k] = v . C_j[k]` for sub-space `j`, accumulated over components in a fixed
    /// order (deterministic scores), 256 codewords wide so it vectorises.
    #[inline]
    pub(super) fn sub_dots(&self, j: usize, v: &[f32], out: &mut [f32; KSUB]) {
        let t = &self.pq_t[j * self.dsub * KSUB..(j + 1) * self.dsub * KSUB];
        out.fill(0.0);
        for (&vd, row) in v.iter().zip(t.chunks_exact(KSUB)) {
            out.iter_mut().zip(row).for_each(|(o, &c)| *o += vd * c);
        }
    }
}

/// `sum_m table[m][code[m]]`, in four independent accumulators (a single one would
/// serialise on the add latency) combined in a fixed order.
#[inline]
pub(super) fn adc(table: &[[f32; KSUB]], code: &[u8]) -> f32 {
    let mut acc = [0f32; 4];
    let (tc, cc) = (table.chunks_exact(4), code.chunks_exact(4));
    let (tr, cr) = (tc.remainder(), cc.remainder());
    for (t, c) in tc.zip(cc) {
        for i in 0..4 {
            acc[i] += t[i][c[i] as usize];
        }
    }
    for (t, &c) in tr.iter().zip(cr) {
        acc[0] += t[c as usize];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}
