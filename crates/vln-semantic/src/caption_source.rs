//! [`CaptionFeatures`]: the "captions" observation setting — the semantic setting's REVERIE
//! objects and geometry, plus what the images say about every view (BLIP caption, DETR
//! detections with crop captions) and the Matterport3D room labels. Feature layout in the
//! crate docs.

use crate::arrays::lookup_row;
use crate::caption_cache::{CaptionCache, DET_GEO, NO_ROOM};
use crate::captions::{COCO_CLASSES, NUM_ROOMS};
use crate::{
    SemanticError, SemanticFeatures, CAPTION_GRID_DIM, CAPTION_SETTING, CAPTION_VIEW_DIM,
    DETECTION_SLOTS, GRID_DIM, OBJ_DIM, VIEW_DIM,
};
use std::path::Path;
use vln_observe::{Observation, ObservationSource, ObserveError, Patches};
use vln_scans::NUM_VIEWS;
use vln_text::MINILM_DIM;

/// Offsets of the caption columns inside a view row (after the semantic view feature).
const CAP: usize = VIEW_DIM;
const DET: usize = CAP + MINILM_DIM;
const CLS: usize = DET + MINILM_DIM;
const ROOM_HERE: usize = CLS + COCO_CLASSES.len();
const ROOM_NEXT: usize = ROOM_HERE + NUM_ROOMS;
const NDET: usize = ROOM_NEXT + NUM_ROOMS;
const _: () = assert!(NDET + 1 == CAPTION_VIEW_DIM);
const _: () = assert!(GRID_DIM + 4 == CAPTION_GRID_DIM);

/// The semantic view columns that describe REVERIE objects: names and the nearest one's
/// scalars, then (apart, after the navigable columns) the sum of their weights.
const OBJECT_COLS: std::ops::Range<usize> = 0..2 * MINILM_DIM + 3;
const OBJECT_WEIGHT_COL: usize = VIEW_DIM - 1;

/// Distance at which a view's caption slot is placed when the view has no detection, m.
const VIEW_SLOT_DIST_M: f32 = 2.5;

/// Which parts of the caption setting a navigator sees, and the setting's name for each choice
/// (packages' `features`, `--features`, `train --setting`): `captions`, then `-norooms`,
/// `-nocrops`, `-noobjects` for each part left out, in that order. Every choice keeps the
/// widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct CaptionParts {
    /// The two room one-hots.
    pub rooms: bool,
    /// The detections' crop captions (their mean columns and the detection grid slots).
    pub crops: bool,
    /// The semantic setting's REVERIE objects in the views (name, scalar and weight columns)
    /// and in the grid memory (their slots). Without them the views and the memory hold only
    /// what the images say and the graph's geometry; REVERIE's object candidates for grounding
    /// stay, as the benchmark gives them.
    pub objects: bool,
}

impl CaptionParts {
    /// The whole setting.
    pub const ALL: CaptionParts = CaptionParts {
        rooms: true,
        crops: true,
        objects: true,
    };
    /// Names by the bits of the parts left out (1 rooms, 2 crops, 4 objects).
    const NAMES: [&'static str; 8] = [
        "captions",
        "captions-norooms",
        "captions-nocrops",
        "captions-norooms-nocrops",
        "captions-noobjects",
        "captions-norooms-noobjects",
        "captions-nocrops-noobjects",
        "captions-norooms-nocrops-noobjects",
    ];

    fn bits(self) -> usize {
        (!self.rooms) as usize | ((!self.crops) as usize) << 1 | ((!self.objects) as usize) << 2
    }

    fn from_bits(b: usize) -> Self {
        CaptionParts {
            rooms: b & 1 == 0,
            crops: b & 2 == 0,
            objects: b & 4 == 0,
        }
    }

    /// The setting's name.
    pub fn name(self) -> &'static str {
        Self::NAMES[self.bits()]
    }

    /// The parts a setting name stands for; `None` for a name that is not a caption setting.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::NAMES
            .iter()
            .position(|n| *n == name)
            .map(Self::from_bits)
    }

    /// Every caption setting name.
    pub fn names() -> impl Iterator<Item = &'static str> {
        Self::NAMES.iter().copied()
    }
}

/// Caption-setting observations: a semantic cache and a caption cache over the same scans.
pub struct CaptionFeatures {
    semantic: SemanticFeatures,
    caps: CaptionCache,
    /// The parts of the setting this source gives (the rest stay 0 or are left out).
    parts: CaptionParts,
}

impl CaptionFeatures {
    /// Opens both caches; every viewpoint of the caption cache must be in the semantic one.
    pub fn open(semantic: &Path, captions: &Path) -> Result<Self, SemanticError> {
        let semantic = SemanticFeatures::open(semantic)?;
        let caps = CaptionCache::open(captions)?;
        for (scan, vps) in &caps.rows {
            for vp in vps.keys() {
                semantic.camera_position(scan, vp).map_err(|_| SemanticError::Malformed {
                    path: caps.path.clone(),
                    msg: format!(
                        "scan {scan}, viewpoint {vp} is not in the semantic cache {}: build both over the same scans",
                        semantic.path().display()
                    ),
                })?;
            }
        }
        Ok(CaptionFeatures {
            semantic,
            caps,
            parts: CaptionParts::ALL,
        })
    }

    /// The same observations without the room labels (both room one-hots 0): the ablation
    /// "captions and detections, no rooms". Same widths, so the same model config.
    pub fn without_rooms(self) -> Self {
        let parts = CaptionParts {
            rooms: false,
            ..self.parts
        };
        self.with_parts(parts)
    }

    /// The same observations without the detections' crop captions: their mean columns stay 0
    /// and detections give no grid slots, so what a detection tells is its class, confidence
    /// and count (the class bag), while every view keeps its caption and caption slot. Crop
    /// captions describe one object of one house ("a wooden chair with a red cushion"); this
    /// is the setting that tests whether they teach the houses rather than the instructions.
    /// Same widths, so the same model config.
    pub fn without_crop_captions(self) -> Self {
        let parts = CaptionParts {
            crops: false,
            ..self.parts
        };
        self.with_parts(parts)
    }

    /// The observations with only `parts` of the setting.
    pub fn with_parts(self, parts: CaptionParts) -> Self {
        CaptionFeatures { parts, ..self }
    }

    /// Build statistics of the caption cache.
    pub fn caption_stats(&self) -> &crate::caption_cache::CaptionStats {
        &self.caps.index.stats
    }

    fn row(&self, scan: &str, vp: &str) -> Result<usize, ObserveError> {
        lookup_row(&self.caps.rows, &self.caps.path, scan, vp)
    }

    fn assemble(&self, sem: Observation, r: usize, pos: [f32; 3]) -> Observation {
        let a = &self.caps.a;
        let mut views = vec![0f32; NUM_VIEWS * CAPTION_VIEW_DIM];
        for ix in 0..NUM_VIEWS {
            let row = &mut views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM];
            row[..VIEW_DIM].copy_from_slice(&sem.views[ix * VIEW_DIM..(ix + 1) * VIEW_DIM]);
            if !self.parts.objects {
                row[..OBJECT_COLS.end].iter_mut().for_each(|x| *x = 0.0);
                row[OBJECT_WEIGHT_COL] = 0.0;
            }
            let s = a.view_sent[r * NUM_VIEWS + ix] as usize;
            self.caps.add_embedding(s, 1.0, &mut row[CAP..DET]);
            if self.parts.rooms && a.vp_room[r] != NO_ROOM {
                row[ROOM_HERE + a.vp_room[r] as usize] = 1.0;
            }
            let next = a.view_next_room[r * NUM_VIEWS + ix];
            if self.parts.rooms && next != NO_ROOM {
                row[ROOM_NEXT + next as usize] = 1.0;
            }
        }
        let (d0, d1) = (a.det_off[r] as usize, a.det_off[r + 1] as usize);
        let mut conf_sum = [0f32; NUM_VIEWS];
        let mut dist_sum = [0f32; NUM_VIEWS];
        for j in d0..d1 {
            let ix = a.det_view[j] as usize;
            let g = &a.det_geo[DET_GEO * j..DET_GEO * (j + 1)];
            let row = &mut views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM];
            if self.parts.crops {
                self.caps
                    .add_embedding(a.det_sent[j] as usize, g[0], &mut row[DET..CLS]);
            }
            let c = &mut row[CLS + a.det_class[j] as usize];
            *c = c.max(g[0]);
            row[NDET] += 1.0;
            conf_sum[ix] += g[0];
            dist_sum[ix] += g[0] * g[3];
        }
        for ix in 0..NUM_VIEWS {
            let row = &mut views[ix * CAPTION_VIEW_DIM..(ix + 1) * CAPTION_VIEW_DIM];
            if conf_sum[ix] > 0.0 {
                row[DET..CLS].iter_mut().for_each(|x| *x /= conf_sum[ix]);
            }
            row[NDET] = row[NDET].ln_1p();
        }

        // Grid slots: the semantic setting's objects, the most confident detections, and one
        // slot per horizontal view for its caption.
        let n_sem = if self.parts.objects {
            sem.patches.len()
        } else {
            0
        };
        let mut dets: Vec<usize> = (d0..d1).collect();
        dets.sort_by(|&x, &y| {
            a.det_geo[DET_GEO * y]
                .total_cmp(&a.det_geo[DET_GEO * x])
                .then(x.cmp(&y))
        });
        dets.truncate(if self.parts.crops { DETECTION_SLOTS } else { 0 });
        let n = n_sem + dets.len() + 12;
        let mut p = Patches {
            feats: Vec::with_capacity(n * CAPTION_GRID_DIM),
            dim: CAPTION_GRID_DIM,
            xy: Vec::with_capacity(n),
            valid: Vec::with_capacity(n),
        };
        for k in 0..n_sem {
            p.feats
                .extend_from_slice(&sem.patches.feats[k * GRID_DIM..(k + 1) * GRID_DIM]);
            p.feats.extend([1.0, 0.0, 0.0, 1.0]);
        }
        p.xy.extend_from_slice(&sem.patches.xy[..n_sem]);
        p.valid.extend_from_slice(&sem.patches.valid[..n_sem]);
        let mut slot = |sent: usize, heading: f32, dist: f32, dz: f32, kind: usize, conf: f32| {
            let at = p.feats.len();
            p.feats.resize(at + CAPTION_GRID_DIM, 0.0);
            let f = &mut p.feats[at..];
            self.caps.add_embedding(sent, 1.0, &mut f[..MINILM_DIM]);
            f[MINILM_DIM] = dz;
            f[MINILM_DIM + 1] = dist;
            f[MINILM_DIM + 2 + kind] = 1.0;
            f[MINILM_DIM + 5] = conf;
            p.xy.push([pos[0] + dist * heading.sin(), pos[1] + dist * heading.cos()]);
            p.valid.push(true);
        };
        for &j in &dets {
            let g = &a.det_geo[DET_GEO * j..DET_GEO * (j + 1)];
            slot(a.det_sent[j] as usize, g[1], g[3], g[4], 1, g[0]);
        }
        for ix in 12..24 {
            let dist = if conf_sum[ix] > 0.0 {
                dist_sum[ix] / conf_sum[ix]
            } else {
                VIEW_SLOT_DIST_M
            };
            let heading = vln_scans::geometry::view_heading(ix) as f32;
            slot(
                a.view_sent[r * NUM_VIEWS + ix] as usize,
                heading,
                dist,
                0.0,
                2,
                1.0,
            );
        }
        Observation {
            views,
            view_dim: CAPTION_VIEW_DIM,
            patches: p,
            objects: sem.objects,
            origin: None,
        }
    }
}

impl ObservationSource for CaptionFeatures {
    fn setting(&self) -> String {
        let parts = self.parts;
        match parts.bits() {
            0 => CAPTION_SETTING.to_string(),
            1 => crate::CAPTION_SETTING_NO_ROOMS.to_string(),
            2 => crate::CAPTION_SETTING_NO_CROPS.to_string(),
            _ => format!(
                "caption perception, setting {} (per-view BLIP captions, DETR detections{}{}, connectivity geometry{}; MiniLM-L6 sentence embeddings; no image features)",
                parts.name(),
                if parts.crops { " with crop captions" } else { " without crop captions" },
                if parts.rooms { ", Matterport3D room labels (scene annotations)" } else { "" },
                if parts.objects {
                    ", the semantic setting's REVERIE objects (scene annotations)"
                } else {
                    "; no REVERIE objects in the views or the memory (object candidates for grounding only)"
                },
            ),
        }
    }

    fn view_dim(&self) -> usize {
        CAPTION_VIEW_DIM
    }

    fn grid_dim(&self) -> usize {
        CAPTION_GRID_DIM
    }

    fn obj_dim(&self) -> Option<usize> {
        Some(OBJ_DIM)
    }

    fn observe(&self, scan: &str, vp: &str) -> Result<Observation, ObserveError> {
        let r = self.row(scan, vp)?;
        let pos = self.semantic.camera_position(scan, vp)?;
        let sem = self.semantic.observe(scan, vp)?;
        Ok(self.assemble(sem, r, pos))
    }
}
