//! Train-time dropout on the model's hidden states: upstream trains with dropout 0.1 after the
//! panorama embedding, on every BERT-style layer's attention and FFN outputs
//! (`hidden_dropout_prob`) and in the pre-norm encoder layers; a model trained without it can
//! fit its 14 k training instructions in ways that do not carry to other houses.
//!
//! It is off unless a caller runs a forward pass inside [`with_dropout`], so evaluation, the
//! fused inference kernels and every checkpoint's outputs are untouched. The masks come from the
//! scope's own seeded [`vln_rng::Rng`], on this thread only (training runs one episode per
//! thread): the same seed gives the same masks, and a resumed run the same steps.

use candle_core::{Result, Tensor};
use std::cell::RefCell;
use vln_rng::Rng;

struct Scope {
    p: f32,
    rng: Rng,
}

thread_local! {
    static SCOPE: RefCell<Option<Scope>> = const { RefCell::new(None) };
}

/// Runs `f` with dropout of probability `p` (in `[0, 1)`; 0 = none) on this thread, its masks
/// drawn from `rng`; the previous state comes back afterwards, also on panic.
pub fn with_dropout<R>(p: f32, rng: Rng, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Scope>);
    impl Drop for Restore {
        fn drop(&mut self) {
            SCOPE.with(|s| *s.borrow_mut() = self.0.take());
        }
    }
    let scope = (p > 0.0 && p < 1.0).then_some(Scope { p, rng });
    let _restore = Restore(SCOPE.with(|s| s.replace(scope)));
    f()
}

/// Whether a dropout scope is open on this thread (the layers then leave their fused
/// residual kernels for the composed ops the mask goes between).
pub(crate) fn active() -> bool {
    SCOPE.with(|s| s.borrow().is_some())
}

/// `x` with each element zeroed with probability `p` and the rest scaled by `1 / (1 − p)`
/// inside a scope; `x` itself outside one.
pub(crate) fn apply(x: &Tensor) -> Result<Tensor> {
    let mask = SCOPE.with(|s| {
        s.borrow_mut().as_mut().map(|sc| {
            let keep = 1.0 / (1.0 - sc.p);
            (0..x.elem_count())
                .map(|_| {
                    if sc.rng.uniform_f32() < sc.p {
                        0.0
                    } else {
                        keep
                    }
                })
                .collect::<Vec<f32>>()
        })
    });
    match mask {
        None => Ok(x.clone()),
        Some(m) => x.mul(&Tensor::from_vec(m, x.shape(), x.device())?.to_dtype(x.dtype())?),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn masks_are_seeded_scaled_and_only_inside_a_scope() {
        let x = Tensor::ones((4, 250), candle_core::DType::F32, &Device::Cpu).unwrap();
        let v = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(apply(&x).unwrap()), v(x.clone()));
        let a = with_dropout(0.25, Rng::new(7), || v(apply(&x).unwrap()));
        let b = with_dropout(0.25, Rng::new(7), || v(apply(&x).unwrap()));
        let c = with_dropout(0.25, Rng::new(8), || v(apply(&x).unwrap()));
        assert_eq!(a, b, "same seed, same mask");
        assert_ne!(a, c, "another seed, another mask");
        let zeros = a.iter().filter(|&&e| e == 0.0).count();
        assert!(
            (200..300).contains(&zeros),
            "{zeros} of 1000 dropped at p 0.25"
        );
        assert!(a.iter().all(|&e| e == 0.0 || (e - 4.0 / 3.0).abs() < 1e-6));
        // The scope closes with the call; p 0 opens none.
        assert!(!active());
        assert!(!with_dropout(0.0, Rng::new(7), active));
        assert_eq!(v(apply(&x).unwrap()), v(x));
    }
}
