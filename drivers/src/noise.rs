//! Deterministic pseudo-random draws for the simulations (encoder noise, PDO losses): SplitMix64,
//! small, fast and well mixed, so a run depends only on its seed.

/// SplitMix64: the next 64 random bits of `state`.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform draw in [0, 1).
pub fn uniform(state: &mut u64) -> f64 {
    (splitmix64(state) >> 11) as f64 / (1u64 << 53) as f64
}

/// A standard normal draw (Box–Muller on two uniform draws).
pub fn gaussian(state: &mut u64) -> f64 {
    let u1 = 1.0 - uniform(state); // (0, 1]: ln is finite
    let u2 = uniform(state);
    (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The normal draws have mean 0 and variance 1 (to sampling accuracy), and a seed repeats.
    #[test]
    fn gaussian_moments_and_repeatability() {
        let mut s = 7;
        let n = 200_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let g = gaussian(&mut s);
            sum += g;
            sq += g * g;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.02, "mean {mean} var {var}");
        let (mut a, mut b) = (42, 42);
        assert_eq!(gaussian(&mut a), gaussian(&mut b));
    }
}
