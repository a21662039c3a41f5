//! `dart-vln features build`: the derived perception caches of the `semantic` and `captions`
//! settings (never committed).

use crate::args::Setting;
use crate::ctx::Ctx;
use crate::feature_cache;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum FeaturesCmd {
    /// Build a feature cache for all scans: `semantic` (REVERIE line-of-sight objects, geometry,
    /// MiniLM names) or `captions` (per-view captions, detections and room labels).
    Build(BuildArgs),
}

#[derive(clap::Args)]
pub struct BuildArgs {
    /// Which cache: semantic, or captions (the caption setting also reads the semantic cache).
    #[arg(long, default_value = "semantic")]
    pub setting: Setting,
    /// Output file (default: the cache folder, see README).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only these scans (comma-separated; with the caption setting, added to the scans the
    /// cache at --out already holds).
    #[arg(long, value_delimiter = ',')]
    pub scans: Option<Vec<String>>,
    /// Text-encoder folder (default: $DART_VLN_TEXT_ENCODER or ../shared/models/minilm-l6).
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
}

pub fn run(ctx: &Ctx, cmd: FeaturesCmd) -> anyhow::Result<()> {
    match cmd {
        FeaturesCmd::Build(a) if a.setting != Setting::Semantic => {
            let out = a.out.unwrap_or_else(feature_cache::default_caption_path);
            let r = feature_cache::build_captions(ctx, &out, a.scans, a.text_encoder.as_deref())?;
            println!(
                "{}: {} scans, {} viewpoints, {} distinct sentences ({} reused from the previous cache), {} detections, {:.1} MB in {:.1} s (embedding {:.1} s)",
                r.path.display(),
                r.stats.scans,
                r.stats.viewpoints,
                r.stats.sentences,
                r.reused,
                r.stats.detections,
                r.bytes as f64 / 1e6,
                r.build_secs,
                r.embed_secs
            );
            Ok(())
        }
        FeaturesCmd::Build(a) => {
            let out = a.out.unwrap_or_else(feature_cache::default_path);
            let r = feature_cache::build(ctx, &out, a.scans, a.text_encoder.as_deref())?;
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
