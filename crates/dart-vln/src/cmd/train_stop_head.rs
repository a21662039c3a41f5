//! `dart-vln train-stop-head`: fit a navigator's STOP critic (`vln_nav::StopHead`) to its own
//! argmax decisions on the train split, and write the navigator package with it.

use crate::args::ModelArgs;
use crate::ctx::Ctx;
use anyhow::Context;
use dart::Variant;
use std::path::PathBuf;
use vln_data::Task;
use vln_nav::stop_head::{StopInputs, STOP_HEAD_FILE};
use vln_nav::ModelPackage;
use vln_train::{StopCriticOptions, StopSample};

#[derive(clap::Args)]
pub struct TrainStopHeadArgs {
    /// Benchmark: r2r or reverie.
    #[arg(long, default_value = "r2r")]
    pub task: Task,
    /// Split whose episodes are rolled out (train; never a split you report).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Only the first N episodes of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// DART variant of the rollouts.
    #[arg(long, default_value = "baseline")]
    pub variant: Variant,
    #[command(flatten)]
    pub m: ModelArgs,
    /// Folder of the new package: the model's weights and card, its config.json with the
    /// decoding the rollouts ran with (decoding flags included) and `stop_head` set to
    /// `--threshold`, plus stop-head.safetensors and stop-head-log.json.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The decoding rule's success probability written into the new config.json (choose it on
    /// val seen with `eval --stop-head P`).
    #[arg(long, default_value = "0.5", value_parser = crate::args::parse_probability)]
    pub threshold: f32,
    /// What the critic reads: `all` (the navigator's [STOP] and current-viewpoint token states
    /// and the scalars), `scalars` (STOP probability now and best so far, decision index,
    /// metres walked, metres from the start, nodes visited, instruction words), or either with
    /// `-match` (plus, for the caption and the crop captions, the best over the views here of
    /// the cosine with the instruction's last step, its best-matching step and the whole).
    #[arg(long, default_value = "all", value_parser = vln_nav::stop_head::StopInputs::NAMES)]
    pub inputs: String,
    /// Hidden units of the critic.
    #[arg(long, default_value_t = 64)]
    pub hidden: usize,
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Share of episodes held out to choose the epoch.
    #[arg(long, default_value_t = 0.1)]
    pub holdout: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(ctx: &Ctx, a: TrainStopHeadArgs) -> anyhow::Result<()> {
    if !(a.holdout > 0.0 && a.holdout < 1.0) {
        anyhow::bail!("--holdout {}: expected a share in (0, 1)", a.holdout);
    }
    let model_dir = a.m.model_dir(a.task);
    if a.out == model_dir {
        anyhow::bail!("--out {}: the model's own folder", a.out.display());
    }
    let inputs = StopInputs::parse(&a.inputs).context("--inputs")?;
    let t0 = std::time::Instant::now();
    let mut session = a.m.session(ctx, a.task, &a.split, a.limit, None)?;
    // The rollouts are the navigator's own decisions: no critic in them.
    session.package.stop_head = None;
    session.load_stop_head(&model_dir)?;
    let nav = session.navigator(dart::DartConfig::for_variant(a.variant));
    let texts = session.encode_all(&nav)?;
    let traced = session.run_traced(&nav, &texts, "rollouts", ctx.quiet, true)?;
    let rollout_secs = t0.elapsed().as_secs_f64();

    let mut samples = Vec::new();
    for (i, (ep, (_, steps))) in session.episodes.iter().zip(&traced).enumerate() {
        let scan = session.scans.get(&ep.scan)?;
        let idx = |vps: &[String]| -> anyhow::Result<Vec<usize>> {
            vps.iter()
                .map(|v| scan.index_of(v).with_context(|| ep.instr_id.clone()))
                .collect()
        };
        let (reference, goals) = (idx(&ep.path)?, idx(&ep.goals)?);
        for s in steps {
            let vp = scan.index_of(&s.viewpoint)?;
            let all = s
                .stop_features
                .as_deref()
                .context("a collecting rollout kept no critic input")?;
            let features = inputs.select(all).to_vec();
            samples.push(StopSample {
                features,
                success: vln_metrics::success_at(a.task, &scan, vp, &reference, &goals),
                episode: i,
            });
        }
    }
    let opts = StopCriticOptions {
        hidden: a.hidden,
        epochs: a.epochs,
        lr: a.lr,
        holdout: a.holdout,
        seed: a.seed,
        // The navigator's STOP probability, the first scalar.
        reference_feature: Some(match inputs {
            StopInputs::Scalars | StopInputs::ScalarsMatch => 0,
            StopInputs::All | StopInputs::AllMatch => 2 * session.model.config().hidden_size,
        }),
        ..StopCriticOptions::default()
    };
    let t1 = std::time::Instant::now();
    let fit = vln_train::train_stop_critic(&samples, &opts)?;
    let fit_secs = t1.elapsed().as_secs_f64();
    for e in &fit.epochs {
        tracing::info!(
            "epoch {:>2}: train loss {:.4}, held-out loss {:.4}, held-out accuracy {:.4}",
            e.epoch,
            e.train_loss,
            e.holdout_loss,
            e.holdout_accuracy
        );
    }

    std::fs::create_dir_all(&a.out).with_context(|| a.out.display().to_string())?;
    let members = session.package.ensemble.iter().map(String::as_str);
    for file in [vln_nav::package::WEIGHTS_FILE, "README.md", "card.json"]
        .into_iter()
        .chain(members)
    {
        let from = model_dir.join(file);
        if from.exists() {
            std::fs::copy(&from, a.out.join(file))
                .with_context(|| format!("copying {}", from.display()))?;
        }
    }
    // The decoding the rollouts ran with (the model's, or the flags'), plus the critic's rule.
    let package = ModelPackage {
        stop_head: Some(a.threshold),
        ..session.package.clone()
    };
    package.write_config(&a.out)?;
    fit.head.save(&a.out.join(STOP_HEAD_FILE))?;
    let log = serde_json::json!({
        "model": model_dir,
        "task": a.task.name(),
        "split": a.split,
        "variant": a.variant.to_string(),
        "episodes": session.episodes.len(),
        "decisions": samples.len(),
        "success_share": fit.positive_share,
        "train_decisions": fit.train_samples,
        "holdout_decisions": fit.holdout_samples,
        "inputs": a.inputs,
        "hidden": a.hidden,
        "lr": a.lr,
        "seed": a.seed,
        "best_epoch": fit.best_epoch,
        "holdout_auc": fit.holdout_auc,
        "holdout_auc_of_the_stop_probability": fit.reference_auc,
        "epochs": fit.epochs,
        "rollout_seconds": rollout_secs,
        "fit_seconds": fit_secs,
    });
    vln_data::io::write_atomic(
        &a.out.join("stop-head-log.json"),
        serde_json::to_string_pretty(&log)?.as_bytes(),
    )?;
    tracing::info!(
        "held-out ROC AUC of success-if-stopped: critic {:.4}, the navigator's STOP probability {:.4}",
        fit.holdout_auc,
        fit.reference_auc.unwrap_or(f64::NAN)
    );
    tracing::info!(
        "STOP critic fitted to {} decisions of {} {} episodes ({:.1} % succeed if stopped; epoch {} of {}, rollouts {:.0} s, fit {:.0} s); package in {}",
        samples.len(),
        session.episodes.len(),
        a.split,
        100.0 * fit.positive_share,
        fit.best_epoch,
        a.epochs,
        rollout_secs,
        fit_secs,
        a.out.display()
    );
    Ok(())
}
