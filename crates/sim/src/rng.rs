//! A tiny seeded generator (SplitMix64) with uniform and Gaussian draws.
//!
//! Written here rather than taken from a crate so that a run is reproducible bit for bit from
//! its seed on every platform and every toolchain: the sequence depends only on integer
//! arithmetic and on `f64` operations IEEE 754 defines exactly (`ln`, `cos` and `sqrt` are
//! used in Box-Muller; Rust's `f64::ln`/`cos` come from the platform's libm, so histories are
//! bit-identical on one machine and toolchain, as the determinism tests check).

/// SplitMix64 (Steele, Lea, Flood 2014): 64 bits of state, one multiply-xorshift chain per draw.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimRng {
    state: u64,
    /// A second Gaussian from the last Box-Muller pair, not yet handed out.
    spare: Option<u64>,
}

impl SimRng {
    /// A generator seeded with `seed`.
    pub const fn new(seed: u64) -> SimRng {
        SimRng {
            state: seed,
            spare: None,
        }
    }

    /// A generator for stream `stream` of `seed`: agents of one fleet get distinct, stable
    /// sequences however many there are.
    pub fn derive(seed: u64, stream: u64) -> SimRng {
        let mut r = SimRng::new(seed ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93));
        // Decorrelate neighbouring streams.
        r.next_u64();
        SimRng::new(r.next_u64())
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// True with probability `p` (`p <= 0` or NaN: never; `p >= 1`: always).
    pub fn chance(&mut self, p: f64) -> bool {
        if p.is_nan() || p <= 0.0 {
            return false;
        }
        self.uniform() < p
    }

    /// A standard normal draw (Box-Muller; the second value of each pair is kept for the next
    /// call).
    pub fn gaussian(&mut self) -> f64 {
        if let Some(bits) = self.spare.take() {
            return f64::from_bits(bits);
        }
        // 1 - u is in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        self.spare = Some((r * theta.sin()).to_bits());
        r * theta.cos()
    }

    /// A normal draw with standard deviation `sigma` (0 or negative: exactly 0, no draw).
    pub fn normal(&mut self, sigma: f64) -> f64 {
        if sigma > 0.0 {
            sigma * self.gaussian()
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_sequence() {
        let mut a = SimRng::new(7);
        let mut b = SimRng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
            assert_eq!(a.gaussian().to_bits(), b.gaussian().to_bits());
        }
        assert_ne!(
            SimRng::derive(1, 0).next_u64(),
            SimRng::derive(1, 1).next_u64()
        );
    }

    #[test]
    fn gaussian_has_unit_variance() {
        let mut r = SimRng::new(42);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let g = r.gaussian();
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
        assert_eq!(r.normal(0.0), 0.0);
    }

    #[test]
    fn chance_edges() {
        let mut r = SimRng::new(3);
        assert!(!r.chance(0.0));
        assert!(!r.chance(f64::NAN));
        assert!(r.chance(1.0));
        let hits = (0..100_000).filter(|_| r.chance(0.1)).count();
        assert!((9_000..11_000).contains(&hits), "{hits}");
    }
}
