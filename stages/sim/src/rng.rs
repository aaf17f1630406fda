//! Deterministic randomness: a seeded stream for the scenario's draws, and a stateless hash for
//! per-pixel and per-tube values, so a render is the same whatever the thread split.

/// SplitMix64's finaliser: a good 64-bit mix.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A hash of several words.
pub fn hash(words: &[u64]) -> u64 {
    words.iter().fold(0x5851_F42D_4C95_7F2D, |h, w| mix(h ^ w))
}

/// Uniform in [0, 1) from a hash.
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A standard normal from two hashes (Box–Muller).
pub fn gauss_from(h1: u64, h2: u64) -> f64 {
    let u1 = unit(h1).max(1e-300);
    let u2 = unit(h2);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A seeded stream of draws.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64, stream: &str) -> Self {
        let tag = stream.bytes().fold(0u64, |h, b| mix(h ^ u64::from(b)));
        Self { state: hash(&[seed, tag]) }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.state)
    }

    pub fn uniform(&mut self) -> f64 {
        unit(self.next_u64())
    }

    pub fn gauss(&mut self) -> f64 {
        let (a, b) = (self.next_u64(), self.next_u64());
        gauss_from(a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_repeatable_and_normal() {
        let mut a = Rng::new(7, "x");
        let mut b = Rng::new(7, "x");
        assert_eq!(a.next_u64(), b.next_u64());
        assert_ne!(Rng::new(7, "y").next_u64(), Rng::new(7, "x").next_u64());
        let n = 20_000;
        let draws: Vec<f64> = (0..n).map(|_| a.gauss()).collect();
        let mean = draws.iter().sum::<f64>() / n as f64;
        let var = draws.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }
}
