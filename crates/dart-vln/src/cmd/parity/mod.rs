//! `dart-vln parity`: our GridMM (and DART's decay formula) against upstream PyTorch outputs,
//! per model call (a fixture with `io.safetensors`) or per rollout (a fixture with
//! `rollouts.json`, made by `tools/upstream-rollout`).

mod rollout;

use crate::Ctx;
use anyhow::{bail, Context};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ParityArgs {
    /// Fixture folder: meta.json with io.safetensors and a checkpoint (model calls, e.g.
    /// ../shared/fixtures/gridmm-parity), or with rollouts.json and features/ (whole rollouts,
    /// e.g. tests/fixtures/upstream-rollout).
    pub fixture: PathBuf,
    /// Use these weights (.pt or .safetensors) instead of the fixture's checkpoint. A rollout
    /// fixture names its checkpoint by SHA-256 only, so it needs this.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Rollout fixtures: largest logit/probability difference that still passes.
    #[arg(long, default_value_t = 1e-4)]
    pub tolerance: f32,
}

/// Compares our GridMM (or our whole loop) with upstream PyTorch outputs; exits non-zero unless
/// every tensor is within 1e-4 (every trajectory identical, for rollouts).
pub fn run(ctx: &Ctx, a: ParityArgs) -> anyhow::Result<()> {
    if a.fixture.join(rollout::ROLLOUTS_FILE).is_file() {
        let Some(weights) = a.weights.as_deref() else {
            bail!(
                "{}: a rollout fixture needs --weights (the checkpoint its meta.json names by SHA-256)",
                a.fixture.display()
            );
        };
        let report = rollout::check(ctx, &a.fixture, weights, a.tolerance)
            .with_context(|| format!("rollout parity on {}", a.fixture.display()))?;
        print!("{}", report.table());
        if !report.passed() {
            bail!("rollout parity failed (see the first divergence per variant above)");
        }
        return Ok(());
    }
    let dart_cfg = fixture_decay_config(&a.fixture)?;
    // DART's own read-side formula must reproduce upstream's per-patch weights too.
    let formula = |age: &[f32], visits: &[f32], novelty: &[f32]| -> Vec<f32> {
        age.iter()
            .zip(visits)
            .zip(novelty)
            .map(|((&a, &c), &n)| {
                dart::memory_weight(
                    a.max(0.0).round() as u32,
                    c.max(0.0).round() as u32,
                    n,
                    &dart_cfg,
                )
            })
            .collect()
    };
    let report = gridmm::parity::run_parity(
        &a.fixture,
        a.weights.as_deref(),
        &gridmm::parity::ReadDecay {
            formula: Some(&formula),
            log_prior: &dart::log_prior,
        },
    )
    .with_context(|| format!("parity check on {}", a.fixture.display()))?;
    print!("{}", report.table());
    if !report.passed() {
        bail!(
            "parity failed: some outputs differ from upstream by more than {:e}",
            report.tolerance
        );
    }
    Ok(())
}

/// The decay hyper-parameters a fixture's `meta.json` config was made with (paper defaults otherwise).
fn fixture_decay_config(fixture: &std::path::Path) -> anyhow::Result<dart::DartConfig> {
    let meta: serde_json::Value = vln_data::io::read_json(&fixture.join("meta.json"))?;
    let c = &meta["config"];
    let mut d = dart::DartConfig::default();
    let f = |k: &str, default: f64| c[k].as_f64().unwrap_or(default);
    d.decay_lambda = f("dynamic_memory_decay_lambda", d.decay_lambda);
    d.repeat_weight = f("dynamic_memory_repeat_weight", d.repeat_weight);
    d.min_mem_weight = f("dynamic_memory_min_mem_weight", d.min_mem_weight);
    d.max_mem_weight = f("dynamic_memory_max_mem_weight", d.max_mem_weight);
    Ok(d)
}
