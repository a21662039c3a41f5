//! Opt-in wall-clock spans for finding where a call spends its time: set `GRIDMM_PROFILE=1`,
//! run, then print [`report`]. Disabled (the default) a span costs one relaxed atomic load.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static STATE: AtomicU8 = AtomicU8::new(0); // 0 unknown, 1 off, 2 on
static TOTALS: Mutex<BTreeMap<&'static str, (f64, u64)>> = Mutex::new(BTreeMap::new());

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
pub struct Span(Option<(&'static str, Instant)>);

pub fn span(name: &'static str) -> Span {
    Span(enabled().then(|| (name, Instant::now())))
}

impl Drop for Span {
    fn drop(&mut self) {
        if let Some((name, t)) = self.0 {
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let mut m = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
            let e = m.entry(name).or_insert((0.0, 0));
            e.0 += ms;
            e.1 += 1;
        }
    }
}

/// Accumulated `(name, total ms, count)` since the last [`reset`], by name.
pub fn report() -> Vec<(&'static str, f64, u64)> {
    let m = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
    m.iter().map(|(k, (ms, n))| (*k, *ms, *n)).collect()
}

pub fn reset() {
    TOTALS.lock().unwrap_or_else(|e| e.into_inner()).clear();
}
