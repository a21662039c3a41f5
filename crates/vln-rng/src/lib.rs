//! # vln-rng — the one deterministic RNG every seeded draw in the workspace uses
//!
//! [`Rng`] is SplitMix64 (Steele, Lea & Flood 2014): 64 bits of state, one add and a
//! finaliser per draw. Everything the workspace draws from a seed comes from it: the synthetic
//! observation features and the HDF5 test fixtures (`vln-observe`), the paired-bootstrap
//! resamples (`vln-metrics`), and the initial weights, data order, teacher/sample draws and
//! sampled rollouts of training (`vln-train`).
//!
//! It is written by hand rather than taken from `rand` on purpose: the published model cards
//! (their train logs, weights and bootstrap intervals) are reproducible only if each stream is
//! the same bit for bit forever, and an external crate may change its algorithms, its
//! float conversions or its range reduction between versions. These ~100 lines never change;
//! the unit tests below pin the first outputs of every method.
//!
//! The methods are not interchangeable: each user's stream depends on the exact method it
//! calls, so two ways of drawing an index below `n` coexist under different names
//! ([`Rng::below_mul_shift`], [`Rng::below_float`]), as do two ways of seeding
//! ([`Rng::from_state`], [`Rng::new`]). A new use may pick any of them; an existing use must
//! never switch.

use serde::{Deserialize, Serialize};

/// The SplitMix64 increment, the 64-bit golden ratio.
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// A SplitMix64 generator. Its serde form is `{"state": u64}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng {
    pub state: u64,
}

impl Rng {
    /// A generator whose state is `state` itself. Synthetic observations (seeded by a hash of
    /// seed, scan and viewpoint), the HDF5 test fixtures and the paired bootstrap use this.
    pub const fn from_state(state: u64) -> Self {
        Rng { state }
    }

    /// A generator for `seed`, starting from `seed ^ GOLDEN`. Training (weight init, and via
    /// [`Rng::derive`] every per-episode stream) uses this.
    pub const fn new(seed: u64) -> Self {
        Rng {
            state: seed ^ GOLDEN,
        }
    }

    /// An independent stream for `(seed, a, b)` (training: e.g. stream position and purpose).
    pub fn derive(seed: u64, a: u64, b: u64) -> Self {
        let mut r = Rng::new(seed);
        r.state ^= a.wrapping_mul(0xD1B5_4A32_D192_ED03);
        r.next_u64();
        r.state ^= b.wrapping_mul(0x8CB9_2BA7_2F3D_8DD7);
        r.next_u64();
        r
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform `f32` in [0, 1) from the top 24 bits (synthetic observation features).
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform `f64` in [0, 1) from the top 53 bits (training).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal from two [`Rng::uniform`] draws (Box–Muller, cosine branch; training's
    /// weight init).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Index in `0..n` by Lemire's multiply-shift on the top 32 bits (the paired bootstrap's
    /// resamples). The bias is below `n / 2^32`; `n` must be below `2^32`.
    pub fn below_mul_shift(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// Index in `0..n` as `floor(uniform() * n)` (training's shuffles); 0 when `n` is 0.
    pub fn below_float(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64) as usize % n.max(1)
    }

    /// Fisher–Yates shuffle with [`Rng::below_float`] (training's data order).
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below_float(i + 1);
            v.swap(i, j);
        }
    }

    /// Index drawn from unnormalised non-negative weights with one [`Rng::uniform`] draw
    /// (training's sampled rollouts). Non-finite and non-positive weights are never drawn;
    /// `None` (and no draw) if no weight is positive.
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

/// The expected values were produced by the three generators this crate replaced (in
/// `vln-observe`'s synthetic features, `vln-metrics`'s bootstrap and `vln-train`), run on the
/// same seeds: a failure here means a published stream changed.
#[cfg(test)]
mod tests {
    use super::Rng;

    const SEED: u64 = 2024;

    #[test]
    fn raw_state_stream() {
        let mut r = Rng::from_state(SEED);
        let got: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
        assert_eq!(
            got,
            [
                0x9f6d_8fec_f88e_ecd5,
                0x18e4_30bb_1511_f2d2,
                0x4c6f_7cbf_58db_a57f,
                0x1dbe_69e0_ae9b_b859
            ]
        );
    }

    #[test]
    fn uniform_f32_synthetic() {
        let mut r = Rng::from_state(SEED);
        let got: Vec<u32> = (0..4).map(|_| r.uniform_f32().to_bits()).collect();
        assert_eq!(got, [0x3f1f_6d8f, 0x3dc7_2180, 0x3e98_def8, 0x3ded_f348]);
    }

    #[test]
    fn below_mul_shift_bootstrap() {
        let mut r = Rng::from_state(SEED);
        let got: Vec<usize> = (0..8).map(|_| r.below_mul_shift(200)).collect();
        assert_eq!(got, [124, 19, 59, 23, 166, 110, 27, 119]);
        let mut r = Rng::from_state(SEED);
        let got: Vec<usize> = (0..8).map(|_| r.below_mul_shift(7)).collect();
        assert_eq!(got, [4, 0, 2, 0, 5, 3, 0, 4]);
    }

    #[test]
    fn seeded_stream() {
        let mut r = Rng::new(SEED);
        assert_eq!(r.state, 0x9e37_79b9_7f4a_7bfd);
        let got: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
        assert_eq!(
            got,
            [
                0x6a6a_c8fc_12cc_dd16,
                0x2b4e_f9e4_9996_5fc4,
                0x9d8f_10f5_3a36_1459,
                0xb90a_5037_ecbe_27b9
            ]
        );
        assert_eq!(Rng::new(SEED), Rng::from_state(SEED ^ super::GOLDEN));
    }

    #[test]
    fn derive_streams() {
        assert_eq!(Rng::derive(SEED, 3, 7).state, 0xeea7_8b02_40de_55fd);
        assert_eq!(Rng::derive(0, 0, 7).state, 0x83b6_3c9a_3384_94e0);
        let mut r = Rng::derive(0, 5, 1);
        let got: Vec<u64> = (0..3).map(|_| r.uniform().to_bits()).collect();
        assert_eq!(
            got,
            [
                0x3fba_ef56_76fa_fbd8,
                0x3f80_6c26_ec34_66c0,
                0x3fd3_de53_5f67_a050
            ]
        );
    }

    #[test]
    fn uniform_and_normal_training() {
        let mut r = Rng::new(SEED);
        let got: Vec<u64> = (0..4).map(|_| r.uniform().to_bits()).collect();
        assert_eq!(
            got,
            [
                0x3fda_9ab2_3f04_b336,
                0x3fc5_a77c_f24c_cb2c,
                0x3fe3_b1e2_1ea7_46c2,
                0x3fe7_214a_06fd_97c4
            ]
        );
        let mut r = Rng::new(SEED);
        let got: Vec<u64> = (0..4).map(|_| r.normal().to_bits()).collect();
        assert_eq!(
            got,
            [
                0x3fe4_9e72_6fbc_165f,
                0xbfc5_701a_ac0c_e222,
                0xbff7_a066_9d2b_699e,
                0x3fe2_ee90_dd74_1dab
            ]
        );
    }

    #[test]
    fn below_float_shuffle_categorical_training() {
        let mut r = Rng::new(SEED);
        let got: Vec<usize> = (0..8).map(|_| r.below_float(200)).collect();
        assert_eq!(got, [83, 33, 123, 144, 45, 117, 163, 188]);
        let mut r = Rng::new(0);
        assert!((0..8).all(|_| r.below_float(1) == 0));

        let mut r = Rng::new(SEED);
        let mut v: Vec<usize> = (0..10).collect();
        r.shuffle(&mut v);
        assert_eq!(v, [6, 0, 7, 3, 2, 8, 5, 9, 1, 4]);

        let mut r = Rng::new(SEED);
        let w = [0.5, 0.0, f64::NAN, 2.0, 1.0, f64::INFINITY, 0.25];
        let got: Vec<Option<usize>> = (0..8).map(|_| r.categorical(&w)).collect();
        let s = Some;
        assert_eq!(got, [s(3), s(3), s(3), s(4), s(3), s(3), s(4), s(6)]);
        let before = r;
        assert_eq!(r.categorical(&[0.0, f64::NAN, -1.0]), None);
        assert_eq!(r, before, "no draw when no weight is positive");
    }

    #[test]
    fn serde_form_is_the_state() {
        let r = Rng::derive(SEED, 1, 2);
        let j = serde_json::to_string(&r).unwrap();
        assert_eq!(j, format!("{{\"state\":{}}}", r.state));
        assert_eq!(serde_json::from_str::<Rng>(&j).unwrap(), r);
    }
}
