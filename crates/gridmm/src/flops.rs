//! A running count of the floating-point operations of the model's matrix products (linear
//! layers, attention, grid relevance), so a benchmark can report FLOP per call and GFLOP/s.
//! One multiply-add is 2 FLOP; element-wise work (norms, softmax, GELU) is not counted.
//! Counted per calling thread (a product's own worker threads do not count again), so a
//! caller measures exactly its own calls even while other threads run the model.

use std::cell::Cell;

thread_local! {
    static FLOPS: Cell<u64> = const { Cell::new(0) };
}

/// Records an `(m × k) · (k × n)` product made by this thread.
pub(crate) fn gemm(m: usize, n: usize, k: usize) {
    FLOPS.with(|c| c.set(c.get() + 2 * (m * n * k) as u64));
}

/// FLOP of the model calls this thread has made so far.
pub fn this_thread() -> u64 {
    FLOPS.with(|c| c.get())
}

#[cfg(test)]
mod tests {
    use crate::nn::Linear;
    use candle_core::{Device, Tensor};

    #[test]
    fn a_linear_layer_counts_two_flop_per_multiply_add() {
        let dev = Device::Cpu;
        let w = Tensor::ones((5, 4), candle_core::DType::F32, &dev).unwrap();
        let lin = Linear::from_parts(w, None).unwrap();
        let x = Tensor::ones((2, 3, 4), candle_core::DType::F32, &dev).unwrap();
        let before = super::this_thread();
        lin.forward_fused(&x, None, crate::fast::Act::None).unwrap();
        assert_eq!(super::this_thread() - before, 2 * 6 * 5 * 4);
        // The composed path (as under autograd) counts the same.
        let before = super::this_thread();
        crate::fast::with_composed(|| lin.forward_fused(&x, None, crate::fast::Act::None)).unwrap();
        assert_eq!(super::this_thread() - before, 2 * 6 * 5 * 4);
    }
}
