//! The softmax normaliser of a scan's scores, vectorised.
//!
//! A cross-scan search needs `log(sum(exp(scale * score)))` over every view: one exp per
//! view. Scalar libm `expf`, one view at a time behind a data-dependent branch, took a sixth
//! as long as the dot products themselves (perf, 10,203 views of 512 floats). Here the
//! maximum and the sum are each one branch-free pass in 16 independent lanes, which the
//! compiler turns into vector instructions, with an `exp` that is a polynomial the lanes can
//! share.

/// Independent accumulators: 16 floats fill one AVX-512 register, or four SSE2 ones.
const LANES: usize = 16;

/// `exp(x)` for `x <= 0`, within 2e-7 relative error of the exact value down to
/// `x = -87` (below that, where `expf` would be denormal or 0, it returns `exp(-87)`, about
/// 1.6e-38, which adds nothing next to the largest term, 1). Cephes' `expf`: `x = n ln 2 +
/// r` with `|r| <= ln 2 / 2`, a degree-7 polynomial for `e^r`, and `2^n` written into the
/// exponent bits. Rounding `x / ln 2` to the nearest integer by adding and subtracting
/// 1.5 * 2^23 keeps it free of calls, so it vectorises.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const ROUNDER: f32 = 12_582_912.0; // 1.5 * 2^23
    let x = x.max(-87.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUNDER;
    let n = shifted - ROUNDER;
    // ln 2 in two parts, so that n * LN2_HI is exact.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_2e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    // The low bits of `shifted` hold n (two's complement): 2^n is (n + 127) << 23.
    let n_bits = shifted.to_bits().wrapping_sub(ROUNDER.to_bits()) as i32;
    e_r * f32::from_bits((n_bits + 127).wrapping_shl(23) as u32)
}

/// The largest `scale * s` over `scores` (-inf when empty).
pub fn max_scaled(scores: &[f32], scale: f32) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = scores.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (m, &s) in lanes.iter_mut().zip(chunk) {
            *m = m.max(s * scale);
        }
    }
    tail.iter()
        .map(|&s| s * scale)
        .chain(lanes)
        .fold(f32::NEG_INFINITY, f32::max)
}

/// `sum(exp(scale * s - max))` over `scores`, for `max` at least every `scale * s` (from
/// [`max_scaled`]); summed in f64 across lanes, f32 within a lane.
pub fn sum_exp_scaled(scores: &[f32], scale: f32, max: f32) -> f64 {
    let mut lanes = [0f32; LANES];
    let chunks = scores.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (acc, &s) in lanes.iter_mut().zip(chunk) {
            *acc += exp_nonpositive(s * scale - max);
        }
    }
    tail.iter()
        .map(|&s| exp_nonpositive(s * scale - max))
        .chain(lanes)
        .map(f64::from)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_2e_7_of_the_exact_value_on_its_range() {
        let mut worst = 0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let exact = (x as f64).exp();
            let rel = ((exp_nonpositive(x) as f64) - exact).abs() / exact;
            worst = worst.max(rel);
        }
        assert!(worst < 2e-7, "worst relative error {worst:e}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        // Below the range: tiny, positive, finite; never NaN or infinite.
        for x in [-87.5f32, -100.0, -1e30, f32::NEG_INFINITY] {
            let e = exp_nonpositive(x);
            assert!(e > 0.0 && e < 2e-38, "{x}: {e}");
        }
    }

    #[test]
    fn max_and_sum_match_a_plain_f64_loop_on_every_tail_length() {
        for n in [0usize, 1, 5, 15, 16, 17, 33, 349, 1000] {
            let scores: Vec<f32> = (0..n)
                .map(|i| ((i * 7919 % 1000) as f32 / 1000.0) * 0.6 - 0.2)
                .collect();
            let scale = 100.0;
            let max = max_scaled(&scores, scale);
            let expected_max = scores
                .iter()
                .map(|&s| s * scale)
                .fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max.to_bits(), expected_max.to_bits(), "n {n}");
            let sum = sum_exp_scaled(&scores, scale, max);
            let expected: f64 = scores
                .iter()
                .map(|&s| ((s * scale) as f64 - max as f64).exp())
                .sum();
            assert!(
                (sum - expected).abs() <= 1e-6 * expected.max(1e-30),
                "n {n}: {sum} vs {expected}"
            );
        }
    }
}
