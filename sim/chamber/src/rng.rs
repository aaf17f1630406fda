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

/// Standard normal draws from one hash each, by table (a frame draws one per pixel, millions,
/// where Box–Muller's logarithm and cosine cost more than the rest of the frame's finish).
pub struct NormalTable {
    /// The normal quantiles at the midpoints of 2^16 equal bins of probability (so the draw
    /// is exact in distribution to within a bin; its tails end at ±4.3).
    quantiles: Vec<f32>,
}

impl NormalTable {
    /// A standard normal draw from the top 16 bits of `h`.
    pub fn draw(&self, h: u64) -> f32 {
        self.quantiles[(h >> 48) as usize]
    }
}

/// The one table, made at first use.
pub fn standard_normal_table() -> &'static NormalTable {
    static TABLE: std::sync::OnceLock<NormalTable> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let bins = 1 << 16;
        NormalTable {
            quantiles: (0..bins)
                .map(|k| inverse_normal_cdf((k as f64 + 0.5) / bins as f64) as f32)
                .collect(),
        }
    })
}

/// The standard normal quantile of `p` in (0, 1): Acklam's rational approximation (relative
/// error under 1.2e-9), which is ample for noise.
pub fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let tail = |q: f64| {
        let q = (-2.0 * q.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail(p)
    } else if p > 1.0 - 0.02425 {
        -tail(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A seeded stream of draws.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64, stream: &str) -> Self {
        let tag = stream.bytes().fold(0u64, |h, b| mix(h ^ u64::from(b)));
        Self {
            state: hash(&[seed, tag]),
        }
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
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    /// The table's draws are standard normal: mean, variance and the share beyond 1σ, 2σ, 3σ
    /// over a million hashes, and its quantiles where the normal's are.
    #[test]
    fn table_draws_are_standard_normal() {
        let table = standard_normal_table();
        let n = 1_000_000u64;
        let draws: Vec<f64> = (0..n).map(|k| f64::from(table.draw(mix(k)))).collect();
        let mean = draws.iter().sum::<f64>() / n as f64;
        let var = draws.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.005 && (var - 1.0).abs() < 0.005,
            "mean {mean}, variance {var}"
        );
        for (sigmas, share) in [(1.0, 0.3173), (2.0, 0.0455), (3.0, 0.0027)] {
            let beyond = draws.iter().filter(|d| d.abs() > sigmas).count() as f64 / n as f64;
            assert!(
                (beyond - share).abs() < 0.1 * share + 2e-4,
                "beyond {sigmas} sigma: {beyond} (normal: {share})"
            );
        }
        assert!((inverse_normal_cdf(0.975) - 1.959964).abs() < 1e-6);
        assert!((inverse_normal_cdf(0.001) + 3.090232).abs() < 1e-6);
        assert!(inverse_normal_cdf(0.5).abs() < 1e-12);
    }
}
