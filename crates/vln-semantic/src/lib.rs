//! # vln-semantic — observations without image features: the `semantic` and `captions` settings
//!
//! No image features exist for this project, so the agent perceives *what is where*: REVERIE's
//! annotated objects placed at their world positions, the connectivity graph's geometry, and
//! object names embedded by the frozen MiniLM-L6 text encoder ([`vln_text::MiniLm`]). This crate
//!
//! * [`build`] — [`build_cache`]: one deterministic safetensors file for all scans;
//! * [`source`] — [`SemanticFeatures`], the [`vln_observe::ObservationSource`] over that file;
//! * [`captions`] — the readers of the image-derived text files (per-view BLIP captions and
//!   DETR detections, `captions/<scan>.json`; room labels, `rooms/vp2room_label.json`);
//! * [`caption_cache`] — [`build_caption_cache`]: their records and one MiniLM embedding per
//!   distinct sentence (207,750 in all: `dart-vln features build --setting captions`, 193 MB,
//!   27 min on 2 cores), reused by a rebuild;
//! * [`CaptionFeatures`] — the `captions` setting: the semantic setting plus what the images
//!   say about every view (layout below).
//!
//! ## What is perceived at viewpoint `v`
//!
//! * **Line-of-sight (LOS) objects**: the union, deduplicated by objId, of the objects annotated
//!   in `REVERIE/BBoxes.json` at `v` and at every viewpoint in `v`'s connectivity `visible`
//!   list, each placed at its `REVERIE/objpos.json` world position. Direction from `v`'s camera:
//!   heading `atan2(dx, dy)` (clockwise from +y), elevation `atan2(dz, hypot(dx, dy))`, 3-D
//!   distance. The nearest [`BuildOptions::los_cap`] (40) are kept (ties by objId). Each
//!   object lies in the view [`vln_scans::geometry::closest_view`] of its direction; objects
//!   annotated at `v` itself additionally lie in every view of their `visible_pos` list (the
//!   annotators' views), since a nearby object spans several views.
//! * **Navigable neighbours** (the graph's `unobstructed` edges): view, distance, height change.
//! * **REVERIE object candidates**: the objects annotated at `v` itself (~2 m range), nearest
//!   [`BuildOptions::obj_cap`] (20), with objpos directions and the largest 2-D box.
//!
//! Object names (`#` → space) are embedded once each with MiniLM sentence embeddings
//! (`e(name)`, 384-d, unit norm), one name per forward pass.
//!
//! ## Feature layout (f32, assembled by `SemanticFeatures`' [`observe`](vln_observe::ObservationSource::observe) from the cache)
//!
//! **Views** `36 × VIEW_DIM` with [`VIEW_DIM`] = 776, view index as in `vln_scans::geometry`:
//!
//! | cols | meaning |
//! |---|---|
//! | `0..384` | Σ over objects in the view of `w·e(name)`, `w = exp(−d/σ)`, σ = [`SIGMA_M`] = 3 m |
//! | `384..768` | `e(name)` of the nearest object in the view (0 if none) |
//! | 768 | `ln(1 + n)`, n objects in the view |
//! | 769 | `exp(−d_nearest/σ)` (0 if none) |
//! | 770 | nearest object's height above the camera, m (0 if none) |
//! | 771 | 1 if a navigable neighbour lies in the view |
//! | 772 | distance to the nearest such neighbour, m (0 if none) |
//! | 773 | its height change (z_neighbour − z_here), m (0 if none) |
//! | 774 | number of navigable neighbours in the view |
//! | 775 | Σ w over the view's objects |
//!
//! **Grid patches** (one slot per LOS object, `valid = true`, `xy` = object world x, y),
//! [`GRID_DIM`] = 386: `e(name)` (384), height above the camera (m), distance from `v` (m).
//!
//! **Objects** ([`OBJ_DIM`] = 386): `e(name)`, distance (m), height above the camera (m);
//! `directions` = absolute [heading, elevation] (rad) of the objpos centre from `v`; `sizes` =
//! the largest `bbox2d` `[w, h]` (pixels of 640×480); `ids` = REVERIE objIds.
//!
//! GroundingDINO detections (`objects/<scan>.json`) are **not** used: their headings showed no
//! direction signal against the REVERIE objects of the same name under any tested convention
//! (see [`build`] and [`BuildOptions::detections`]).
//!
//! ## The `captions` setting
//!
//! Everything of the semantic setting, plus per view the BLIP caption and the DETR detections
//! (class, crop caption, box), per viewpoint its Matterport3D room label, and per navigable
//! candidate the room it leads into. Room labels and REVERIE objects are scene annotations,
//! not image features.
//!
//! **Views** `36 × CAPTION_VIEW_DIM` ([`CAPTION_VIEW_DIM`] = 1,685):
//!
//! | cols | meaning |
//! |---|---|
//! | `0..776` | the semantic view feature above |
//! | `776..1160` | `e(caption)` of the view |
//! | `1160..1544` | confidence-weighted mean of `e(crop caption)` over the view's detections (0 if none) |
//! | `1544..1624` | COCO class bag: the best confidence of each of the 80 classes in the view |
//! | `1624..1654` | room label of this viewpoint, one-hot (0s if unlabelled) |
//! | `1654..1684` | room label of the nearest navigable neighbour in the view, one-hot (0s if none) |
//! | 1684 | `ln(1 + n)`, n detections in the view |
//!
//! **Grid slots** ([`CAPTION_GRID_DIM`] = 390: the 386 columns of a semantic slot, a kind
//! one-hot — REVERIE object, detection, view caption — and a confidence): the semantic setting's
//! object slots; the [`DETECTION_SLOTS`] (48) most confident detections, `e(crop caption)`,
//! placed in the world from the box (direction of its centre, distance from its bottom edge on
//! the floor, see [`caption_cache`]); and one slot per horizontal view (row 1) for its
//! caption, along the view's heading at the confidence-weighted mean distance of its detections
//! (2.5 m without any). So a place seen from several viewpoints is held by several slots that
//! differ, which gives read-side decay something to choose between.
//!
//! **Objects**: those of the semantic setting (REVERIE).
//!
//! [`CaptionFeatures::without_rooms`] (`captions-norooms`) zeroes both room one-hots;
//! [`CaptionFeatures::without_crop_captions`] (`captions-nocrops`) zeroes the crop-caption
//! mean and gives detections no grid slots; [`CaptionParts::objects`] off (`captions-noobjects`)
//! zeroes the REVERIE object columns of the views (names, scalars, weight sum) and leaves their
//! grid slots out, so the views and the memory hold what the images say plus the graph's
//! geometry. [`CaptionParts`] names every combination; all keep the widths, so one model
//! config serves them all.
//!
//! ## Full build (90 scans, 10,567 viewpoints; 2 CPU cores)
//!
//! ~20 s (of which ~19 s embed the 1,322 distinct names), 13.8 MB, byte-identical across
//! builds; 23.4 line-of-sight objects per viewpoint before the 40 cap, 21.3 after (max 165);
//! 122 viewpoints (1.2 %) see no annotated object; 3.6 REVERIE candidates per viewpoint;
//! `observe` ≈ 11–33 µs. Run `cargo run -p vln-semantic --release --example
//! build_semantic_cache -- OUT.safetensors` to rebuild and print these.

mod arrays;
pub mod build;
pub mod caption_cache;
mod caption_source;
pub mod captions;
pub mod source;

use std::path::{Path, PathBuf};

pub use build::{build_cache, BuildOptions, CacheReport};
pub use caption_cache::{
    build_caption_cache, caption_cache_scans, CaptionReport, CaptionStats, CAPTION_CACHE_FILE,
};
pub use caption_source::{CaptionFeatures, CaptionParts};
pub use source::SemanticFeatures;
use vln_text::MINILM_DIM;

/// Distance scale of the view pooling weights `exp(−d/σ)`, metres.
pub const SIGMA_M: f32 = 3.0;
/// Width of a view feature.
pub const VIEW_DIM: usize = 2 * MINILM_DIM + 8;
/// Width of a grid-memory slot feature.
pub const GRID_DIM: usize = MINILM_DIM + 2;
/// Width of a REVERIE object-candidate feature.
pub const OBJ_DIM: usize = MINILM_DIM + 2;
/// Width of a view feature in the caption setting: the semantic view feature, then the
/// caption, the detections, the class bag, the two room one-hots and the detection count.
pub const CAPTION_VIEW_DIM: usize =
    VIEW_DIM + 2 * MINILM_DIM + captions::COCO_CLASSES.len() + 2 * captions::NUM_ROOMS + 1;
/// Width of a grid slot in the caption setting: the semantic slot, a kind one-hot (REVERIE
/// object, detection, view caption) and a confidence.
pub const CAPTION_GRID_DIM: usize = GRID_DIM + 4;
/// Column ranges of a caption-setting view that hold sentence embeddings: the view's caption
/// and the crop-caption mean (what `train --view-text-match` matches against the instruction).
pub const CAPTION_SENTENCE_COLS: [[usize; 2]; 2] = [
    [VIEW_DIM, VIEW_DIM + MINILM_DIM],
    [VIEW_DIM + MINILM_DIM, VIEW_DIM + 2 * MINILM_DIM],
];
/// Column ranges of a caption-setting view that hold the two room one-hots: the viewpoint's
/// room and the room of the nearest navigable neighbour in the view (what `train
/// --view-room-match` matches against the rooms the instruction names).
pub const CAPTION_ROOM_COLS: [[usize; 2]; 2] = [
    [
        VIEW_DIM + 2 * MINILM_DIM + captions::COCO_CLASSES.len(),
        VIEW_DIM + 2 * MINILM_DIM + captions::COCO_CLASSES.len() + captions::NUM_ROOMS,
    ],
    [
        VIEW_DIM + 2 * MINILM_DIM + captions::COCO_CLASSES.len() + captions::NUM_ROOMS,
        VIEW_DIM + 2 * MINILM_DIM + captions::COCO_CLASSES.len() + 2 * captions::NUM_ROOMS,
    ],
];
/// Consecutive column groups of a view feature, for a model that embeds each group on its own
/// (`gridmm::GridMMConfig::image_feat_groups`): the object-name sum, the nearest object's
/// name, its three scalars, and the navigable-neighbour columns with the object weight sum.
pub const VIEW_GROUPS: [usize; 4] = [MINILM_DIM, MINILM_DIM, 3, 5];
/// The caption setting's view groups: the semantic ones, then the caption, the crop-caption
/// mean, the class bag, and the two room one-hots with the detection count.
pub const CAPTION_VIEW_GROUPS: [usize; 8] = [
    MINILM_DIM,
    MINILM_DIM,
    3,
    5,
    MINILM_DIM,
    MINILM_DIM,
    captions::COCO_CLASSES.len(),
    2 * captions::NUM_ROOMS + 1,
];
const _: () = {
    let (mut a, mut i) = (0, 0);
    while i < VIEW_GROUPS.len() {
        a += VIEW_GROUPS[i];
        i += 1;
    }
    assert!(a == VIEW_DIM);
    let (mut b, mut j) = (0, 0);
    while j < CAPTION_VIEW_GROUPS.len() {
        b += CAPTION_VIEW_GROUPS[j];
        j += 1;
    }
    assert!(b == CAPTION_VIEW_DIM);
};
/// Most detections per viewpoint that become grid slots (the most confident).
pub const DETECTION_SLOTS: usize = 48;
/// Caption cache format version, checked on open.
pub const CAPTION_CACHE_VERSION: u32 = 1;
/// The caption observation setting, printed in every output.
pub const CAPTION_SETTING: &str = "caption perception (per-view BLIP captions and DETR detections with crop captions, Matterport3D room labels, plus the semantic setting's REVERIE objects and geometry; MiniLM-L6 sentence embeddings; no image features). Room labels and REVERIE objects are scene annotations, not image features";
/// The caption setting without room labels (the ablation), printed in every output.
pub const CAPTION_SETTING_NO_ROOMS: &str = "caption perception without room labels (per-view BLIP captions and DETR detections with crop captions, plus the semantic setting's REVERIE objects and geometry; MiniLM-L6 sentence embeddings; no image features). REVERIE objects are scene annotations, not image features";
/// The caption setting without the detections' crop captions, printed in every output.
pub const CAPTION_SETTING_NO_CROPS: &str = "caption perception without crop captions (per-view BLIP captions, DETR detection classes and counts, Matterport3D room labels, plus the semantic setting's REVERIE objects and geometry; MiniLM-L6 sentence embeddings; no image features). Room labels and REVERIE objects are scene annotations, not image features";
/// Cache file name used by [`build_cache`] when given a directory.
pub const CACHE_FILE: &str = "semantic-features.safetensors";
/// Cache format version, checked on open.
pub const CACHE_VERSION: u32 = 1;
/// The observation setting, printed in every output.
pub const SETTING: &str = "semantic perception (REVERIE line-of-sight objects at objpos positions + connectivity geometry, MiniLM-L6 name embeddings; no images)";

#[derive(Debug, thiserror::Error)]
pub enum SemanticError {
    #[error("cannot read {path}: {msg}")]
    Io { path: PathBuf, msg: String },
    #[error("{what} not found: expected {path}")]
    Missing { what: String, path: PathBuf },
    #[error("{path}: {msg}")]
    Malformed { path: PathBuf, msg: String },
    #[error(transparent)]
    Text(#[from] vln_text::TextError),
    #[error("{0}")]
    Data(#[from] vln_data::DataError),
    #[error("{0}")]
    Scan(#[from] vln_scans::ScanError),
    #[error("{0}")]
    Task(#[from] vln_tasks::TaskError),
}

impl SemanticError {
    pub(crate) fn io(path: &Path, e: std::io::Error) -> Self {
        SemanticError::Io {
            path: path.to_path_buf(),
            msg: e.to_string(),
        }
    }
}
