//! The training stream: seeded shuffles of the training split, consumed one pass after another.

use vln_rng::Rng;
use vln_tasks::Episode;

/// The training split as a stream of episodes keyed by their position in it: pass `p` is a
/// shuffle of all episodes with `Rng::derive(seed, p, 7)`. Epochs are slices of the stream, so
/// the episode at a position, and the draws it seeds, do not depend on the epoch size or on
/// where a run was resumed.
pub(crate) struct Stream<'a> {
    eps: &'a [Episode],
    seed: u64,
    /// The order of the pass last read.
    order: Option<(u64, Vec<usize>)>,
}

impl<'a> Stream<'a> {
    pub(crate) fn new(eps: &'a [Episode], seed: u64) -> Self {
        Stream {
            eps,
            seed,
            order: None,
        }
    }

    /// Index into the split of the episode at stream position `pos`.
    fn index(&mut self, pos: u64) -> usize {
        let n = self.eps.len();
        let pass = pos / n as u64;
        if self.order.as_ref().is_none_or(|(p, _)| *p != pass) {
            let mut order: Vec<usize> = (0..n).collect();
            Rng::derive(self.seed, pass, 7).shuffle(&mut order);
            self.order = Some((pass, order));
        }
        self.order.as_ref().expect("set above").1[(pos % n as u64) as usize]
    }

    /// The `b` episodes from position `pos` on, each with its position (the key of its draws,
    /// see [`crate::Trainer::batch_step`]).
    pub(crate) fn batch(&mut self, pos: u64, b: usize) -> Vec<(u64, &'a Episode)> {
        let eps = self.eps;
        (0..b)
            .map(|i| {
                let pos = pos + i as u64;
                (pos, &eps[self.index(pos)])
            })
            .collect()
    }
}
