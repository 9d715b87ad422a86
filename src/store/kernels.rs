//! The dot-product kernels: `out[i] = rows[i] · query` over rows of f32 or f16 values, with
//! the fastest code this CPU runs (AVX-512, else AVX2 + FMA, else portable Rust).
//!
//! They live in `store`, beside the vector files, and not in `search`: they depend on
//! nothing but `half` and `std::arch`, the vector files
//! ([`super::vectors::VectorFile::dot_rows`]) score their mapped rows with them, and `search`
//! (the exact scan, the HNSW distance) reaches them through the store it already depends on.
//! Under `search` they would make the store depend on the layer built on top of it.
use half::f16;

/// A dot-product kernel: the portable one, or one for an x86-64 vector extension.
///
/// [`Kernel::best`] is chosen once per process from what the CPU reports; every kernel
/// computes the same dot products up to f32 rounding (they sum in different orders), and
/// the unit tests compare each one with the portable kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Portable Rust in 16 independent lanes (SSE2 on x86-64); f16 widened one value at a time.
    Portable,
    /// AVX2 + FMA, 8-wide, four rows at a time; f16 widened by F16C.
    Avx2,
    /// AVX-512 (F, BW, VL), 16-wide, four rows at a time, masked tails; f16 widened by
    /// `vcvtph2ps`.
    Avx512,
}

/// Rows scored together: the query is loaded once per block and each row has its own
/// accumulator, so four independent FMA chains hide the FMA latency.
const BLOCK: usize = 4;

/// How far ahead (in bytes past the current block) the vector kernels prefetch, so that
/// the next 4 KiB page is already on its way when the hardware prefetcher, which stops at
/// page boundaries, would have to start again.
const PREFETCH_BYTES: usize = 2048;

impl Kernel {
    /// Every kernel, slowest first.
    pub const ALL: [Kernel; 3] = [Kernel::Portable, Kernel::Avx2, Kernel::Avx512];

    /// Its name (`portable`, `avx2`, `avx512`).
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run it.
    pub fn is_available(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The kernels this CPU can run, slowest first.
    pub fn available() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_available())
            .collect()
    }

    /// The fastest kernel this CPU can run (detected once).
    pub fn best() -> Kernel {
        use std::sync::atomic::{AtomicU8, Ordering};
        static BEST: AtomicU8 = AtomicU8::new(u8::MAX);
        match BEST.load(Ordering::Relaxed) {
            0 => Kernel::Portable,
            1 => Kernel::Avx2,
            2 => Kernel::Avx512,
            _ => {
                let best = Kernel::available().pop().unwrap_or(Kernel::Portable);
                BEST.store(best as u8, Ordering::Relaxed);
                best
            }
        }
    }

    /// `out[i] = rows[i] · query` (f32 rows) with this kernel; the portable one if the CPU
    /// cannot run it. Rows are consecutive runs of `query.len()` values; `out` gets one value
    /// per complete row, up to its length.
    pub fn dot_many(self, rows: &[f32], query: &[f32], out: &mut [f32]) {
        self.dot_rows(rows, query, out);
    }

    /// `out[i] = rows[i] · query` for f16 rows (widened to f32, products summed in f32).
    pub fn dot_many_f16(self, rows: &[f16], query: &[f32], out: &mut [f32]) {
        self.dot_rows(rows, query, out);
    }

    /// [`Kernel::dot_many`] for either stored value type.
    fn dot_rows<T: RowValue>(self, rows: &[T], query: &[f32], out: &mut [f32]) {
        let n = out
            .len()
            .min(rows.len().checked_div(query.len()).unwrap_or(0));
        let (rows, out) = (&rows[..n * query.len()], &mut out[..n]);
        if query.is_empty() {
            out.fill(0.0);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        match self {
            // SAFETY: the CPU has the features each function is compiled for.
            Kernel::Avx512 if self.is_available() => {
                return unsafe { x86::many_avx512(rows, query, out) };
            }
            Kernel::Avx2 if self.is_available() => {
                return unsafe { x86::many_avx2(rows, query, out) };
            }
            _ => {}
        }
        for (o, row) in out.iter_mut().zip(rows.chunks_exact(query.len())) {
            *o = dot_lanes(row, query);
        }
    }
}

/// A value type rows are stored in (f32 or f16): what the kernels read and widen to f32.
trait RowValue: Copy + Into<f32> {
    /// Bytes per value.
    const SIZE: usize;
}
impl RowValue for f32 {
    const SIZE: usize = 4;
}
impl RowValue for f16 {
    const SIZE: usize = 2;
}

/// `out[i] = rows[i] · query` for consecutive rows of `query.len()` values, with the best
/// kernel this CPU runs ([`Kernel::best`]: AVX-512, else AVX2+FMA, else portable).
pub fn dot_many(rows: &[f32], query: &[f32], out: &mut [f32]) {
    Kernel::best().dot_many(rows, query, out);
}

/// [`dot_many`] for f16 rows, widened inside the kernel (no intermediate buffer).
pub fn dot_many_f16(rows: &[f16], query: &[f32], out: &mut [f32]) {
    Kernel::best().dot_many_f16(rows, query, out);
}

/// Dot product of two slices of equal length.
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut out = [0.0f32];
    dot_many(a, b, &mut out);
    out[0]
}

/// Dot product in 16 independent lanes so the compiler vectorises it (the portable kernel);
/// f16 values are widened one at a time.
#[inline(always)]
fn dot_lanes<T: RowValue>(a: &[T], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (*x).into() * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            acc[k] += x[k].into() * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The x86-64 kernels. Each takes `rows.len() == out.len() * query.len()`, `query` not empty.
///
/// A row's dot product is summed in the same order whether it is scored in a block of
/// [`BLOCK`] rows or alone (one generic routine does both), so its score never depends on
/// which rows it was scored with: chunk `c` of the row (16 values for AVX-512, 8 for AVX2,
/// the masked or scalar tail last) goes into accumulator `c % 2`, and the result is the
/// horizontal sum of the two accumulators added (plus the scalar tail, AVX2).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{BLOCK, PREFETCH_BYTES, RowValue as Source};

    /// Prefetches the cache line `offset + PREFETCH_BYTES` past `base` (a hint: an address
    /// past the end of the mapping is harmless, and no reference to it is formed).
    #[inline(always)]
    fn prefetch_ahead(base: *const u8, offset: usize) {
        let p = base.wrapping_add(offset + PREFETCH_BYTES) as *const i8;
        // SAFETY: prefetching is a hint that never faults.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p) };
    }

    #[inline]
    #[target_feature(enable = "avx")]
    fn hsum256(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }

    /// 16 values of row data at `p` as f32.
    #[inline(always)]
    unsafe fn load16<T: Source>(p: *const T) -> __m512 {
        // SAFETY: the caller guarantees 16 readable values at `p`; the kernels using this
        // are compiled with AVX-512F.
        unsafe {
            if T::SIZE == 4 {
                _mm512_loadu_ps(p as *const f32)
            } else {
                _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
            }
        }
    }

    /// The lanes of `mask` of row data at `p` as f32 (the others 0; nothing else is read).
    #[inline(always)]
    unsafe fn load16_masked<T: Source>(mask: __mmask16, p: *const T) -> __m512 {
        // SAFETY: masked-off lanes are not accessed; the kernels are compiled with
        // AVX-512F/BW/VL.
        unsafe {
            if T::SIZE == 4 {
                _mm512_maskz_loadu_ps(mask, p as *const f32)
            } else {
                _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(mask, p as *const i16))
            }
        }
    }

    /// 8 values of row data at `p` as f32.
    #[inline(always)]
    unsafe fn load8<T: Source>(p: *const T) -> __m256 {
        // SAFETY: the caller guarantees 8 readable values at `p`; the kernels using this
        // are compiled with AVX2, FMA and F16C.
        unsafe {
            if T::SIZE == 4 {
                _mm256_loadu_ps(p as *const f32)
            } else {
                _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i))
            }
        }
    }

    /// Dot products of `R` consecutive rows at `base` with `query` (AVX-512).
    #[inline(always)]
    unsafe fn rows_avx512<T: Source, const R: usize>(base: *const T, query: &[f32]) -> [f32; R] {
        let dim = query.len();
        let full = dim / 16 * 16;
        let mask: __mmask16 = ((1u32 << (dim - full)) - 1) as u16;
        let q = query.as_ptr();
        // SAFETY (all loads): row r spans base + r*dim .. + dim values, which the caller
        // guarantees readable; masked loads touch only the lanes below `dim`.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            let mut j = 0;
            while j + 32 <= full {
                let (q0, q1) = (_mm512_loadu_ps(q.add(j)), _mm512_loadu_ps(q.add(j + 16)));
                for (r, a) in acc.iter_mut().enumerate() {
                    let p = base.add(r * dim + j);
                    if R > 1 {
                        // The same place in the next block, and PREFETCH_BYTES beyond.
                        prefetch_ahead(p as *const u8, R * dim * T::SIZE);
                        if T::SIZE == 4 {
                            prefetch_ahead(p.add(16) as *const u8, R * dim * T::SIZE);
                        }
                    }
                    a[0] = _mm512_fmadd_ps(load16(p), q0, a[0]);
                    a[1] = _mm512_fmadd_ps(load16(p.add(16)), q1, a[1]);
                }
                j += 32;
            }
            if j < full {
                let q0 = _mm512_loadu_ps(q.add(j));
                for (r, a) in acc.iter_mut().enumerate() {
                    a[0] = _mm512_fmadd_ps(load16(base.add(r * dim + j)), q0, a[0]);
                }
            }
            if mask != 0 {
                let slot = (full / 16) % 2;
                let qt = _mm512_maskz_loadu_ps(mask, q.add(full));
                for (r, a) in acc.iter_mut().enumerate() {
                    let v = load16_masked(mask, base.add(r * dim + full));
                    a[slot] = _mm512_fmadd_ps(v, qt, a[slot]);
                }
            }
            acc.map(|[a0, a1]| _mm512_reduce_add_ps(_mm512_add_ps(a0, a1)))
        }
    }

    /// Dot products of `R` consecutive rows at `base` with `query` (AVX2 + FMA).
    #[inline(always)]
    unsafe fn rows_avx2<T: Source, const R: usize>(base: *const T, query: &[f32]) -> [f32; R] {
        let dim = query.len();
        let full = dim / 8 * 8;
        let q = query.as_ptr();
        // SAFETY (all loads): row r spans base + r*dim .. + dim values, which the caller
        // guarantees readable.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            let mut j = 0;
            while j + 16 <= full {
                let (q0, q1) = (_mm256_loadu_ps(q.add(j)), _mm256_loadu_ps(q.add(j + 8)));
                for (r, a) in acc.iter_mut().enumerate() {
                    let p = base.add(r * dim + j);
                    if R > 1 && (T::SIZE == 4 || j % 32 == 0) {
                        prefetch_ahead(p as *const u8, R * dim * T::SIZE);
                    }
                    a[0] = _mm256_fmadd_ps(load8(p), q0, a[0]);
                    a[1] = _mm256_fmadd_ps(load8(p.add(8)), q1, a[1]);
                }
                j += 16;
            }
            if j < full {
                let q0 = _mm256_loadu_ps(q.add(j));
                for (r, a) in acc.iter_mut().enumerate() {
                    a[0] = _mm256_fmadd_ps(load8(base.add(r * dim + j)), q0, a[0]);
                }
            }
            let mut out = [0f32; R];
            for (r, (o, [a0, a1])) in out.iter_mut().zip(acc).enumerate() {
                let row = std::slice::from_raw_parts(base.add(r * dim + full), dim - full);
                let tail: f32 = row
                    .iter()
                    .zip(&query[full..])
                    .map(|(x, y)| (*x).into() * y)
                    .sum();
                *o = hsum256(_mm256_add_ps(a0, a1)) + tail;
            }
            out
        }
    }

    /// Rows of f32 or f16 values, AVX-512. Safety: the CPU has AVX-512F/BW/VL.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn many_avx512<T: Source>(rows: &[T], query: &[f32], out: &mut [f32]) {
        let dim = query.len();
        let mut base = rows.as_ptr();
        let mut blocks = out.chunks_exact_mut(BLOCK);
        // SAFETY: `rows` holds out.len() rows of `dim` values, visited in order.
        unsafe {
            for o in &mut blocks {
                o.copy_from_slice(&rows_avx512::<T, BLOCK>(base, query));
                base = base.add(BLOCK * dim);
            }
            for o in blocks.into_remainder() {
                *o = rows_avx512::<T, 1>(base, query)[0];
                base = base.add(dim);
            }
        }
    }

    /// Rows of f32 or f16 values, AVX2 + FMA (+ F16C). Safety: the CPU has AVX2, FMA, F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn many_avx2<T: Source>(rows: &[T], query: &[f32], out: &mut [f32]) {
        let dim = query.len();
        let mut base = rows.as_ptr();
        let mut blocks = out.chunks_exact_mut(BLOCK);
        // SAFETY: `rows` holds out.len() rows of `dim` values, visited in order.
        unsafe {
            for o in &mut blocks {
                o.copy_from_slice(&rows_avx2::<T, BLOCK>(base, query));
                base = base.add(BLOCK * dim);
            }
            for o in blocks.into_remainder() {
                *o = rows_avx2::<T, 1>(base, query)[0];
                base = base.add(dim);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1) (xorshift), some exactly representable in f16.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn naive(row: &[f32], q: &[f32]) -> f64 {
        row.iter().zip(q).map(|(a, b)| *a as f64 * *b as f64).sum()
    }

    #[test]
    fn every_kernel_matches_the_portable_one_f32_and_f16_with_tails() {
        let kernels = Kernel::available();
        assert_eq!(kernels[0], Kernel::Portable);
        assert_eq!(Kernel::best(), *kernels.last().unwrap());
        for dim in [
            1usize, 2, 7, 8, 9, 15, 16, 17, 31, 32, 33, 48, 63, 64, 65, 100, 512, 515, 768,
        ] {
            for n in [0usize, 1, 2, 3, 4, 5, 7, 8, 9, 13] {
                let rows = values(n * dim, (dim * 1000 + n) as u64);
                let q = values(dim, dim as u64 + 7);
                let halves: Vec<f16> = rows.iter().map(|&x| f16::from_f32(x)).collect();
                let widened: Vec<f32> = halves.iter().map(|x| x.to_f32()).collect();
                let mut reference = vec![0f32; n];
                let mut reference16 = vec![0f32; n];
                Kernel::Portable.dot_many(&rows, &q, &mut reference);
                Kernel::Portable.dot_many_f16(&halves, &q, &mut reference16);
                for i in 0..n {
                    let row = &rows[i * dim..(i + 1) * dim];
                    let exact = naive(row, &q);
                    let scale: f64 = row
                        .iter()
                        .zip(&q)
                        .map(|(a, b)| (*a as f64 * *b as f64).abs())
                        .sum();
                    let tol = 1e-6 * scale.max(1.0);
                    assert!(
                        (reference[i] as f64 - exact).abs() <= tol,
                        "portable dim {dim} row {i}"
                    );
                    let exact16 = naive(&widened[i * dim..(i + 1) * dim], &q);
                    assert!(
                        (reference16[i] as f64 - exact16).abs() <= tol,
                        "portable f16 dim {dim} row {i}"
                    );
                }
                for &k in &kernels {
                    // An `out` longer than the rows: only complete rows are written.
                    let mut got = vec![f32::NAN; n + 1];
                    let mut got16 = vec![f32::NAN; n + 1];
                    k.dot_many(&rows, &q, &mut got);
                    k.dot_many_f16(&halves, &q, &mut got16);
                    assert!(
                        got[n].is_nan() && got16[n].is_nan(),
                        "{k:?} wrote past the rows"
                    );
                    for i in 0..n {
                        let row = &rows[i * dim..(i + 1) * dim];
                        let scale: f64 = row
                            .iter()
                            .zip(&q)
                            .map(|(a, b)| (*a as f64 * *b as f64).abs())
                            .sum();
                        let tol = 2e-6 * scale.max(1.0);
                        assert!(
                            (got[i] - reference[i]).abs() as f64 <= tol,
                            "{k:?} f32 dim {dim} n {n} row {i}: {} vs {}",
                            got[i],
                            reference[i]
                        );
                        assert!(
                            (got16[i] - reference16[i]).abs() as f64 <= tol,
                            "{k:?} f16 dim {dim} n {n} row {i}: {} vs {}",
                            got16[i],
                            reference16[i]
                        );
                    }
                }
            }
        }
        // Unaligned slices (an odd offset into the buffer) give the same results.
        let dim = 37;
        let buf = values(11 * dim + 1, 99);
        let q = values(dim, 5);
        for &k in &kernels {
            let (mut a, mut b) = (vec![0f32; 11], vec![0f32; 11]);
            k.dot_many(&buf[1..], &q, &mut a);
            Kernel::Portable.dot_many(&buf[1..], &q, &mut b);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-5, "{k:?} unaligned");
            }
        }
    }
}
