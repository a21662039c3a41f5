//! `dart-vln features build`: the semantic-perception feature cache (derived, never committed).

use crate::ctx::Ctx;
use crate::semantic_cache;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum FeaturesCmd {
    /// Build the semantic feature cache (REVERIE line-of-sight objects, geometry, MiniLM names) for all scans.
    Build(BuildArgs),
}

#[derive(clap::Args)]
pub struct BuildArgs {
    /// Output file (default: the cache folder, see README).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only these scans (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub scans: Option<Vec<String>>,
    /// Text-encoder folder (default: $DART_VLN_TEXT_ENCODER or ../shared/models/minilm-l6).
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
}

pub fn run(ctx: &Ctx, cmd: FeaturesCmd) -> anyhow::Result<()> {
    match cmd {
        FeaturesCmd::Build(a) => {
            let out = a.out.unwrap_or_else(semantic_cache::default_path);
            let r = semantic_cache::build(ctx, &out, a.scans, a.text_encoder.as_deref())?;
            println!(
                "{}: {} scans, {} viewpoints, {:.1} MB in {:.1} s ({})",
                r.path.display(),
                r.stats.scans,
                r.stats.viewpoints,
                r.bytes as f64 / 1e6,
                r.build_secs,
                r.setting
            );
            Ok(())
        }
    }
}
