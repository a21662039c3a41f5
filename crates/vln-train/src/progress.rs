//! Progress while an epoch runs: the terminal bar and the periodic log line.

use crate::BatchStats;
use indicatif::{ProgressBar, ProgressStyle};

/// The bar of epoch `epoch` over `len` episodes (hidden unless `show`: no terminal, `--quiet`).
pub(crate) fn epoch_bar(show: bool, len: usize, epoch: usize) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    bar.set_message(epoch.to_string());
    bar
}

/// The line logged every `log_every` batches: the epoch's running loss and agreement (`agg`),
/// the last step's gradient norm, and where the time goes (wall ms per supervised step, episodes
/// per second, thread-ms in forward and backward), `secs` after the epoch started.
pub(crate) fn batch_line(
    epoch: usize,
    done: usize,
    epoch_size: usize,
    agg: &BatchStats,
    last: &BatchStats,
    secs: f64,
) -> String {
    let goal = match agg.goal_steps {
        0 => String::new(),
        n => format!(" goal {:.4}", agg.goal_loss_sum / n as f64),
    };
    let cost = match agg.path_cost_episodes {
        0 => String::new(),
        n => format!(" path cost {:.2} m", agg.path_cost_sum / n as f64),
    };
    let scst = match agg.scst_episodes {
        0 => String::new(),
        n => format!(
            " spl sampled {:.3} greedy {:.3}",
            agg.scst_sampled_spl / n as f64,
            agg.scst_greedy_spl / n as f64
        ),
    };
    format!(
        "epoch {epoch} {done}/{epoch_size} loss {:.4}{goal}{cost}{scst} agree {:.3} gnorm {:.2} {:.1} ms/step {:.2} eps/s (fwd {:.0} / bwd {:.0} thread-ms/step)",
        agg.nav_loss_sum / agg.steps.max(1) as f64,
        agg.agree as f64 / agg.steps.max(1) as f64,
        last.grad_norm,
        1e3 * secs / agg.steps.max(1) as f64,
        done as f64 / secs,
        1e3 * agg.fwd_secs / agg.steps.max(1) as f64,
        1e3 * agg.bwd_secs / agg.steps.max(1) as f64,
    )
}
