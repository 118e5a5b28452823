//! Branch-free sine and cosine that the compiler can vectorize across lanes.
//!
//! The batched kernel evaluates sin φ and cos φ 16 times per control step and instance; libm's
//! scalar `sin_cos` would dominate the step. This version reduces the argument by multiples of π/2
//! (three-part Cody–Waite constants, exact for |x| < 2^20 or so) and evaluates Taylor polynomials on
//! |r| ≤ π/4, with quadrant selection by bit operations only, so every lane runs the same
//! instructions. Accuracy: within a few ulp of libm for |x| ≤ 1e5 (tested).

const FRAC_2_PI: f64 = std::f64::consts::FRAC_2_PI;
// π/2 split so that k·PIO2_1 and k·PIO2_2 are exact for |k| < 2^20.
const PIO2_1: f64 = 1.570_796_326_734_125_6; // first 33 bits of π/2
const PIO2_2: f64 = 6.077_100_506_303_966e-11; // next 33 bits
const PIO2_3: f64 = 2.022_266_248_795_950_6e-21; // the rest
/// 1.5·2^52: adding and subtracting it rounds to the nearest integer, and its low mantissa bits
/// then hold that integer (mod 2^51).
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

/// Returns (sin x, cos x).
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    let shifted = x * FRAC_2_PI + ROUND_MAGIC;
    let quadrant = shifted.to_bits();
    let k = shifted - ROUND_MAGIC;
    let r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3;
    let r2 = r * r;
    // sin r = r − r³/3! + … + r¹⁵/15!  (next term < 5e-17 on |r| ≤ π/4)
    let sp = 1.0 / 1_307_674_368_000.0;
    let sp = sp * -r2 + 1.0 / 6_227_020_800.0;
    let sp = sp * -r2 + 1.0 / 39_916_800.0;
    let sp = sp * -r2 + 1.0 / 362_880.0;
    let sp = sp * -r2 + 1.0 / 5_040.0;
    let sp = sp * -r2 + 1.0 / 120.0;
    let sp = sp * -r2 + 1.0 / 6.0;
    let sin_r = r - r * r2 * sp;
    // cos r = 1 − r²/2! + … + r¹⁶/16!
    let cp = 1.0 / 20_922_789_888_000.0;
    let cp = cp * -r2 + 1.0 / 87_178_291_200.0;
    let cp = cp * -r2 + 1.0 / 479_001_600.0;
    let cp = cp * -r2 + 1.0 / 3_628_800.0;
    let cp = cp * -r2 + 1.0 / 40_320.0;
    let cp = cp * -r2 + 1.0 / 720.0;
    let cp = cp * -r2 + 1.0 / 24.0;
    let cos_r = 1.0 - 0.5 * r2 + r2 * r2 * cp;
    // Quadrant q: sin x = (sin r, cos r, −sin r, −cos r)[q], cos x = (cos r, −sin r, −cos r, sin r)[q].
    let swap = quadrant & 1 != 0;
    let (s, c) = if swap { (cos_r, sin_r) } else { (sin_r, cos_r) };
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = (quadrant.wrapping_add(1) & 2) << 62;
    (
        f64::from_bits(s.to_bits() ^ sin_sign),
        f64::from_bits(c.to_bits() ^ cos_sign),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulp_error(got: f64, want: f64) -> f64 {
        (got - want).abs() / want.abs() / f64::EPSILON
    }

    #[test]
    fn agrees_with_libm_across_a_wide_range() {
        let mut worst: f64 = 0.0;
        let mut x = -1.0e5;
        while x < 1.0e5 {
            let (s, c) = sin_cos(x);
            let (ws, wc) = x.sin_cos();
            // absolute error relative to 1 (the values are O(1)): a few ulp of 1.0
            worst = worst.max((s - ws).abs()).max((c - wc).abs());
            x += 0.731;
        }
        assert!(worst < 4.0 * f64::EPSILON, "worst abs error {worst:e}");
        // Near the origin the relative error matters.
        for i in 1..1000 {
            let x = i as f64 * 1e-3;
            let (s, _) = sin_cos(x);
            assert!(ulp_error(s, x.sin()) < 4.0, "x={x}");
        }
        for special in [
            0.0,
            -0.0,
            std::f64::consts::FRAC_PI_2,
            std::f64::consts::PI,
            -std::f64::consts::PI,
        ] {
            let (s, c) = sin_cos(special);
            assert!((s - special.sin()).abs() < 1e-15 && (c - special.cos()).abs() < 1e-15);
        }
    }
}
