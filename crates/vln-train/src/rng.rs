//! A small deterministic RNG (SplitMix64), so runs depend on the seed only.

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rng {
    pub state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
        }
    }

    /// An independent stream for `(seed, a, b)` (e.g. epoch and episode index).
    pub fn derive(seed: u64, a: u64, b: u64) -> Self {
        let mut r = Rng::new(seed);
        r.state ^= a.wrapping_mul(0xD1B5_4A32_D192_ED03);
        r.next_u64();
        r.state ^= b.wrapping_mul(0x8CB9_2BA7_2F3D_8DD7);
        r.next_u64();
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64) as usize % n.max(1)
    }

    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }

    /// Index drawn from unnormalised non-negative weights (`None` if all are 0).
    pub fn categorical(&mut self, w: &[f64]) -> Option<usize> {
        let total: f64 = w.iter().filter(|x| x.is_finite() && **x > 0.0).sum();
        if total <= 0.0 {
            return None;
        }
        let mut u = self.uniform() * total;
        let mut last = None;
        for (i, &x) in w.iter().enumerate() {
            if x.is_finite() && x > 0.0 {
                last = Some(i);
                if u < x {
                    return Some(i);
                }
                u -= x;
            }
        }
        last
    }
}
