//! Opt-in wall-clock spans for finding where a call spends its time: set `GRIDMM_PROFILE=1`,
//! run, then print [`report`]. Each span also records the matrix-product FLOP its thread made
//! inside it ([`crate::flops`]), so a report shows how close a call runs to the CPU's peak.
//! Under nested parallelism (episodes on the worker pool, each call splitting its work) a thread
//! that waits for a stolen chunk may run other work meanwhile, whose time and FLOP then count in
//! the waiting span: compare shares with a sampling profiler, not with span wall times.
//! Disabled (the default) a span costs one relaxed atomic load.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static STATE: AtomicU8 = AtomicU8::new(0); // 0 unknown, 1 off, 2 on
static TOTALS: Mutex<BTreeMap<&'static str, Totals>> = Mutex::new(BTreeMap::new());

/// What the spans of one name add up to.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Totals {
    /// Wall milliseconds, summed over threads.
    pub ms: f64,
    /// Spans closed.
    pub count: u64,
    /// Matrix-product FLOP made inside them (by the threads that opened them).
    pub flop: u64,
}

fn enabled() -> bool {
    match STATE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let on = std::env::var_os("GRIDMM_PROFILE").is_some_and(|v| v != "0" && !v.is_empty());
            STATE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
    }
}

/// Times the enclosing scope under `name` (when profiling is on).
pub struct Span(Option<(&'static str, Instant, u64)>);

pub fn span(name: &'static str) -> Span {
    Span(enabled().then(|| (name, Instant::now(), crate::flops::this_thread())))
}

impl Drop for Span {
    fn drop(&mut self) {
        if let Some((name, t, flop0)) = self.0 {
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let flop = crate::flops::this_thread() - flop0;
            let mut m = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
            let e = m.entry(name).or_default();
            e.ms += ms;
            e.count += 1;
            e.flop += flop;
        }
    }
}

/// Accumulated totals since the last [`reset`], by span name.
pub fn report() -> Vec<(&'static str, Totals)> {
    let m = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
    m.iter().map(|(k, t)| (*k, *t)).collect()
}

pub fn reset() {
    TOTALS.lock().unwrap_or_else(|e| e.into_inner()).clear();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_span_records_the_flop_its_thread_made_inside_it() {
        STATE.store(2, Ordering::Relaxed);
        crate::flops::gemm(3, 4, 5); // before the span: not its own
        {
            let _s = span("test.flop_span");
            crate::flops::gemm(2, 3, 4);
            crate::flops::gemm(1, 1, 1);
        }
        let t = report()
            .into_iter()
            .find(|(n, _)| *n == "test.flop_span")
            .map(|(_, t)| t)
            .expect("span recorded");
        assert_eq!((t.count, t.flop), (1, 2 * 24 + 2));
        assert!(t.ms >= 0.0);
    }
}
