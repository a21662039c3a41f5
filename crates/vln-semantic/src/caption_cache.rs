//! Building and reading the caption cache: the image-derived text of every view turned into
//! records (which sentence, which detection, where in the world) plus one MiniLM embedding per
//! distinct sentence. Deterministic: the same inputs give the same bytes.
//!
//! ## File layout
//!
//! | name | dtype, shape | meaning |
//! |---|---|---|
//! | `sent.emb` | F16 `[N, 384]` | MiniLM sentence embedding of sentence `k` (f16 halves the file; unit vectors lose ≤ 5e-4 per entry) |
//! | `sent.text` / `sent.off` | U8 `[bytes]` / U32 `[N+1]` | the sentences, UTF-8, so a rebuild embeds only new ones |
//! | `vp.room` | U8 `[V]` | room label index, 255 = none |
//! | `view.sent` | U32 `[V·36]` | sentence of the view's BLIP caption |
//! | `view.next_room` | U8 `[V·36]` | room of the nearest navigable neighbour in the view, 255 = none |
//! | `det.off` | U32 `[V+1]` | detection rows of viewpoint `i` |
//! | `det.view` / `det.class` | U8 `[D]` | view, COCO class index |
//! | `det.sent` | U32 `[D]` | sentence of the crop caption |
//! | `det.geo` | F32 `[D, 7]` | confidence, heading, elevation (rad, absolute), horizontal distance (m), height above the camera (m), box-centre offset in the view (u right, v up, in −1..1) |
//!
//! Metadata key `dart_vln.captions` holds the JSON [`CaptionIndex`] (no timings or paths).
//!
//! ## Where a detection is placed
//!
//! The box centre's pixel is turned into a ray of the pitched view camera (focal length
//! 240 / tan 30° px, 60° vertical field of view). The distance comes from the box's bottom
//! edge: where that ray meets the floor, `camera height / tan(−elevation)` (the connectivity
//! file's camera height, 1.5 m if it gives none), clamped to 0.5–8 m; when the bottom edge is
//! at or above the horizon (−3°), 3 m. Objects resting on the floor are placed well; wall and
//! ceiling objects are placed at their floor foot-point, which is the right direction and a
//! rough distance.

use crate::arrays::{
    bad, check_version, parse_cache, read_cache_file, serialize_cache, viewpoint_rows, Entry,
    Reader,
};
use crate::captions::{RoomLabels, ScanCaptions};
use crate::{SemanticError, CAPTION_CACHE_VERSION, CAPTION_SETTING};
use safetensors::tensor::Dtype;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vln_data::DataDir;
use vln_scans::geometry::{view_elevation, view_heading};
use vln_scans::{ScanSet, NUM_VIEWS};
use vln_text::{MiniLm, MINILM_DIM};

/// Metadata key of the JSON index inside the safetensors header.
pub const CAPTION_INDEX_KEY: &str = "dart_vln.captions";
/// Cache file name used when given a directory.
pub const CAPTION_CACHE_FILE: &str = "caption-features.safetensors";
/// Columns of `det.geo`.
pub const DET_GEO: usize = 7;
/// "No room" in `vp.room` / `view.next_room`.
pub const NO_ROOM: u8 = 255;
/// Focal length of the 640×480 simulator views, pixels (60° vertical field of view).
pub const FOCAL_PX: f64 = 415.692_193_816_530_5;
const CAMERA_HEIGHT_M: f64 = 1.5;
const DEFAULT_DIST_M: f64 = 3.0;

/// The JSON index of a caption cache.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CaptionIndex {
    pub format: String,
    pub version: u32,
    pub setting: String,
    pub minilm_dim: usize,
    /// SHA-256 of the text encoder's `model.safetensors`: embeddings are reused by a rebuild
    /// only from a cache made with the same weights.
    pub encoder_sha256: String,
    /// `(scan, number of viewpoints)` in row order.
    pub scans: Vec<(String, usize)>,
    pub viewpoints: Vec<String>,
    pub stats: CaptionStats,
}

/// Counts recorded at build time.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct CaptionStats {
    pub scans: usize,
    pub viewpoints: usize,
    pub sentences: usize,
    pub detections: usize,
    /// Detections whose bottom edge is at or above the horizon (placed at the default distance).
    pub detections_default_distance: usize,
    pub viewpoints_without_room: usize,
}

/// What a build reports.
#[derive(Debug, Clone)]
pub struct CaptionReport {
    pub path: PathBuf,
    pub bytes: u64,
    pub stats: CaptionStats,
    pub build_secs: f64,
    pub embed_secs: f64,
    /// Sentences whose embedding came from the previous cache at the same path.
    pub reused: usize,
}

/// Where a detection's box puts it: absolute heading and elevation of the box centre (rad),
/// horizontal distance (m), height above the camera (m), and whether the distance is the
/// default (bottom edge at or above the horizon).
pub fn place_detection(view: usize, bbox: [f32; 4], camera_height: f64) -> ([f64; 4], bool) {
    let [x1, _y1, x2, y2] = bbox.map(f64::from);
    let y1 = f64::from(bbox[1]);
    let pitch = view_elevation(view);
    let ray = |px: f64, py: f64| {
        // Camera frame: x right, y up, z forward; pitch rotates y/z.
        let (x, y) = ((px - 320.0) / FOCAL_PX, (240.0 - py) / FOCAL_PX);
        let fwd = pitch.cos() - y * pitch.sin();
        let up = y * pitch.cos() + pitch.sin();
        let heading = view_heading(view) + x.atan2(fwd);
        let elevation = up.atan2(x.hypot(fwd));
        (heading, elevation)
    };
    let cx = 0.5 * (x1 + x2);
    let (heading, elevation) = ray(cx, 0.5 * (y1 + y2));
    let (_, bottom) = ray(cx, y2);
    let (dist, default) = if bottom < -3f64.to_radians() {
        ((camera_height / (-bottom).tan()).clamp(0.5, 8.0), false)
    } else {
        (DEFAULT_DIST_M, true)
    };
    let heading = vln_scans::geometry::wrap_pi(heading);
    ([heading, elevation, dist, dist * elevation.tan()], default)
}

/// Builds the caption cache for `scans` (all of the connectivity folder if `None`) into `out`
/// (a file, or a directory that receives [`CAPTION_CACHE_FILE`]). `progress(done, total)`
/// follows the sentence embedding, which is most of the time.
pub fn build_caption_cache(
    data: &DataDir,
    text_encoder_dir: &Path,
    out: &Path,
    scans: Option<&[String]>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<CaptionReport, SemanticError> {
    let t0 = std::time::Instant::now();
    let out_path = if out.is_dir() {
        out.join(CAPTION_CACHE_FILE)
    } else {
        out.to_path_buf()
    };
    let rooms_path = data.require(data.rooms_file(), "room labels (rooms/vp2room_label.json)")?;
    let rooms = RoomLabels::load(&rooms_path)?;
    let set = ScanSet::new(data.connectivity_dir());
    let mut scans: Vec<String> = match scans {
        Some(s) => s.to_vec(),
        None => set.list()?,
    };
    scans.sort();
    scans.dedup();
    let encoder = MiniLm::load(text_encoder_dir)?;
    let encoder_sha256 = vln_data::io::sha256_file(&text_encoder_dir.join("model.safetensors"))
        .map_err(|e| bad(text_encoder_dir, e.to_string()))?;
    // Embeddings of an earlier build at the same path, with the same encoder.
    let previous: HashMap<String, Vec<u16>> = CaptionCache::open(&out_path)
        .ok()
        .filter(|c| c.index.encoder_sha256 == encoder_sha256)
        .map(|c| c.sentence_embeddings())
        .unwrap_or_default();

    let mut sentences: Vec<String> = Vec::new();
    let mut sent_ix: HashMap<String, u32> = HashMap::new();
    let mut intern = |s: &str| -> u32 {
        if let Some(&i) = sent_ix.get(s) {
            return i;
        }
        let i = sentences.len() as u32;
        sentences.push(s.to_string());
        sent_ix.insert(s.to_string(), i);
        i
    };
    let mut a = Arrays::default();
    a.det_off.push(0);
    let mut st = CaptionStats::default();
    let mut index_scans = Vec::new();
    let mut viewpoints = Vec::new();
    for scan_id in &scans {
        let scan = set.get(scan_id)?;
        let cap_path = data.require(
            data.captions_file(scan_id),
            "per-view captions (captions/<scan>.json)",
        )?;
        let caps = ScanCaptions::load(&cap_path)?;
        for i in 0..scan.len() {
            let v = scan.viewpoint(i);
            viewpoints.push(v.id.clone());
            let room = rooms.room(scan_id, &v.id)?;
            if room.is_none() {
                st.viewpoints_without_room += 1;
            }
            a.vp_room.push(room.unwrap_or(NO_ROOM));
            // Room of the nearest navigable neighbour in each view.
            let mut next = [(f64::INFINITY, NO_ROOM); NUM_VIEWS];
            for c in scan.candidates(i) {
                let r = rooms.room(scan_id, &scan.viewpoint(c.viewpoint).id)?;
                if c.distance < next[c.view].0 {
                    next[c.view] = (c.distance, r.unwrap_or(NO_ROOM));
                }
            }
            a.view_next_room.extend(next.iter().map(|n| n.1));
            let h = v
                .height
                .filter(|h| (0.5..=2.5).contains(h))
                .unwrap_or(CAMERA_HEIGHT_M);
            for (ix, view) in caps.views(&v.id)?.iter().enumerate() {
                a.view_sent.push(intern(&view.caption));
                for d in &view.detections {
                    let (g, default) = place_detection(ix, d.bbox, h);
                    st.detections_default_distance += default as usize;
                    let [x1, y1, x2, y2] = d.bbox;
                    a.det_view.push(ix as u8);
                    a.det_class.push(d.class as u8);
                    a.det_sent.push(intern(&d.caption));
                    a.det_geo.extend([
                        d.confidence,
                        g[0] as f32,
                        g[1] as f32,
                        g[2] as f32,
                        g[3] as f32,
                        (0.5 * (x1 + x2) - 320.0) / 320.0,
                        (240.0 - 0.5 * (y1 + y2)) / 240.0,
                    ]);
                }
            }
            a.det_off.push(a.det_view.len() as u32);
        }
        index_scans.push((scan_id.clone(), scan.len()));
    }
    st.scans = scans.len();
    st.viewpoints = viewpoints.len();
    st.sentences = sentences.len();
    st.detections = a.det_view.len();

    let te = std::time::Instant::now();
    let todo: Vec<&str> = sentences
        .iter()
        .map(String::as_str)
        .filter(|s| !previous.contains_key(*s))
        .collect();
    let reused = sentences.len() - todo.len();
    let total = todo.len();
    let fresh =
        encoder.sentence_embeddings_batched(&todo, 256, &mut |done| progress(done, total))?;
    let embed_secs = te.elapsed().as_secs_f64();
    let fresh: HashMap<&str, Vec<u16>> = todo
        .iter()
        .zip(fresh)
        .map(|(s, e)| {
            (
                *s,
                e.iter()
                    .map(|&x| half::f16::from_f32(x).to_bits())
                    .collect(),
            )
        })
        .collect();
    let mut emb_f16: Vec<u8> = Vec::with_capacity(sentences.len() * MINILM_DIM * 2);
    for s in &sentences {
        let e = previous
            .get(s)
            .or_else(|| fresh.get(s.as_str()))
            .expect("every sentence embedded");
        emb_f16.extend(e.iter().flat_map(|b| b.to_le_bytes()));
    }
    let index = CaptionIndex {
        format: "dart-vln caption features".into(),
        version: CAPTION_CACHE_VERSION,
        setting: CAPTION_SETTING.into(),
        minilm_dim: MINILM_DIM,
        encoder_sha256,
        scans: index_scans,
        viewpoints,
        stats: st.clone(),
    };
    a.sent_off.push(0);
    for s in &sentences {
        a.sent_text.extend_from_slice(s.as_bytes());
        a.sent_off.push(a.sent_text.len() as u32);
    }
    let bytes = serialize(&a, emb_f16, &index).map_err(|msg| bad(&out_path, msg))?;
    if let Some(dir) = out_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| SemanticError::io(dir, e))?;
    }
    vln_data::io::write_atomic(&out_path, &bytes).map_err(|e| bad(&out_path, e.to_string()))?;
    Ok(CaptionReport {
        path: out_path,
        bytes: bytes.len() as u64,
        stats: st,
        build_secs: t0.elapsed().as_secs_f64(),
        embed_secs,
        reused,
    })
}

/// The record arrays of a caption cache.
#[derive(Default)]
pub(crate) struct Arrays {
    pub vp_room: Vec<u8>,
    pub view_sent: Vec<u32>,
    pub view_next_room: Vec<u8>,
    pub det_off: Vec<u32>,
    pub det_view: Vec<u8>,
    pub det_class: Vec<u8>,
    pub det_sent: Vec<u32>,
    pub det_geo: Vec<f32>,
    pub sent_text: Vec<u8>,
    pub sent_off: Vec<u32>,
}

fn serialize(a: &Arrays, emb_f16: Vec<u8>, index: &CaptionIndex) -> Result<Vec<u8>, String> {
    let nv = index.viewpoints.len();
    let nd = a.det_view.len();
    let u32b = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let tensors: Vec<Entry<'_>> = vec![
        (
            "sent.emb",
            Dtype::F16,
            vec![index.stats.sentences, MINILM_DIM],
            emb_f16,
        ),
        (
            "sent.text",
            Dtype::U8,
            vec![a.sent_text.len()],
            a.sent_text.clone(),
        ),
        (
            "sent.off",
            Dtype::U32,
            vec![index.stats.sentences + 1],
            u32b(&a.sent_off),
        ),
        ("vp.room", Dtype::U8, vec![nv], a.vp_room.clone()),
        (
            "view.sent",
            Dtype::U32,
            vec![nv * NUM_VIEWS],
            u32b(&a.view_sent),
        ),
        (
            "view.next_room",
            Dtype::U8,
            vec![nv * NUM_VIEWS],
            a.view_next_room.clone(),
        ),
        ("det.off", Dtype::U32, vec![nv + 1], u32b(&a.det_off)),
        ("det.view", Dtype::U8, vec![nd], a.det_view.clone()),
        ("det.class", Dtype::U8, vec![nd], a.det_class.clone()),
        ("det.sent", Dtype::U32, vec![nd], u32b(&a.det_sent)),
        (
            "det.geo",
            Dtype::F32,
            vec![nd, DET_GEO],
            a.det_geo.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
    ];
    serialize_cache(&tensors, CAPTION_INDEX_KEY, index)
}

/// The scans a caption cache at `path` holds, from its header alone (`None` if there is no
/// readable caption cache there).
pub fn caption_cache_scans(path: &Path) -> Option<Vec<String>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).ok()?;
    let mut n = [0u8; 8];
    f.read_exact(&mut n).ok()?;
    let n = u64::from_le_bytes(n);
    if n > 200 << 20 {
        return None;
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).ok()?;
    let h: serde_json::Value = serde_json::from_slice(&header).ok()?;
    let index: CaptionIndex =
        serde_json::from_str(h.get("__metadata__")?.get(CAPTION_INDEX_KEY)?.as_str()?).ok()?;
    (index.version == CAPTION_CACHE_VERSION).then(|| index.scans.into_iter().map(|s| s.0).collect())
}

/// A caption cache read into memory and validated.
pub(crate) struct CaptionCache {
    pub path: PathBuf,
    pub index: CaptionIndex,
    /// `[N, 384]` f16 bits.
    pub emb: Vec<u16>,
    pub a: Arrays,
    /// scan → viewpoint id → row
    pub rows: crate::arrays::Rows,
}

impl CaptionCache {
    pub fn open(path: &Path) -> Result<Self, SemanticError> {
        let (path, bytes) = read_cache_file(
            path,
            CAPTION_CACHE_FILE,
            "caption feature cache (build it with `dart-vln features build --setting captions`)",
        )?;
        let (st, index): (_, CaptionIndex) =
            parse_cache(&bytes, &path, CAPTION_INDEX_KEY, "caption feature cache")?;
        check_version(
            &path,
            index.version,
            index.minilm_dim,
            CAPTION_CACHE_VERSION,
        )?;
        let rows = viewpoint_rows(&path, &index.scans, &index.viewpoints)?;
        let nv = index.viewpoints.len();
        let r = Reader {
            st: &st,
            path: &path,
        };
        let (eb, n) = r.raw("sent.emb", Dtype::F16, Some(MINILM_DIM))?;
        if n != index.stats.sentences {
            return Err(bad(
                &path,
                format!("sent.emb: {n} rows, index says {}", index.stats.sentences),
            ));
        }
        let emb: Vec<u16> = eb
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        if emb.iter().any(|&b| !half::f16::from_bits(b).is_finite()) {
            return Err(bad(&path, "sent.emb: non-finite value"));
        }
        let det_off = r.offsets("det.off", nv)?;
        let nd = *det_off.last().expect("nv + 1 offsets") as usize;
        let a = Arrays {
            vp_room: r.u8("vp.room")?,
            view_sent: r.u32("view.sent")?,
            view_next_room: r.u8("view.next_room")?,
            det_view: r.u8("det.view")?,
            det_class: r.u8("det.class")?,
            det_sent: r.u32("det.sent")?,
            det_geo: r.f32("det.geo", nd, DET_GEO)?,
            det_off,
            sent_text: r.u8("sent.text")?,
            sent_off: r.offsets("sent.off", n)?,
        };
        let room_ok = |x: &u8| *x == NO_ROOM || (*x as usize) < crate::captions::NUM_ROOMS;
        if a.vp_room.len() != nv
            || a.view_sent.len() != nv * NUM_VIEWS
            || a.view_next_room.len() != nv * NUM_VIEWS
            || a.det_view.len() != nd
            || a.det_class.len() != nd
            || a.det_sent.len() != nd
            || *a.sent_off.last().expect("n + 1 offsets") as usize != a.sent_text.len()
        {
            return Err(bad(
                &path,
                "record arrays disagree with the index or their offsets",
            ));
        }
        if a.view_sent
            .iter()
            .chain(&a.det_sent)
            .any(|&s| s as usize >= n)
        {
            return Err(bad(
                &path,
                format!("sentence index out of range (sentences: {n})"),
            ));
        }
        if !a.vp_room.iter().chain(&a.view_next_room).all(room_ok)
            || a.det_view.iter().any(|&v| v as usize >= NUM_VIEWS)
            || a.det_class
                .iter()
                .any(|&c| c as usize >= crate::captions::COCO_CLASSES.len())
        {
            return Err(bad(&path, "room, view or class index out of range"));
        }
        Ok(CaptionCache {
            path,
            index,
            emb,
            a,
            rows,
        })
    }

    /// Sentence → its stored f16 embedding bits (what a rebuild reuses).
    pub fn sentence_embeddings(&self) -> HashMap<String, Vec<u16>> {
        let mut m = HashMap::with_capacity(self.a.sent_off.len());
        for (k, w) in self.a.sent_off.windows(2).enumerate() {
            if let Ok(s) = std::str::from_utf8(&self.a.sent_text[w[0] as usize..w[1] as usize]) {
                m.insert(
                    s.to_string(),
                    self.emb[k * MINILM_DIM..(k + 1) * MINILM_DIM].to_vec(),
                );
            }
        }
        m
    }

    /// Adds `w ·` the embedding of sentence `k` to `out` (384 entries).
    pub fn add_embedding(&self, k: usize, w: f32, out: &mut [f32]) {
        for (o, &b) in out
            .iter_mut()
            .zip(&self.emb[k * MINILM_DIM..(k + 1) * MINILM_DIM])
        {
            *o += w * half::f16::from_bits(b).to_f32();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_on_the_floor_straight_ahead_is_placed_by_its_bottom_edge() {
        // View 12: heading 0, elevation 0. Bottom edge 100 px below the centre row.
        let bottom = 340.0;
        let ([h, e, d, dz], default) = place_detection(12, [300.0, 200.0, 340.0, bottom], 1.5);
        assert!(h.abs() < 1e-9, "heading {h}");
        let want = 1.5 / (100.0 / FOCAL_PX);
        assert!((d - want).abs() < 1e-9, "distance {d} vs {want}");
        assert!(!default);
        // Centre is 30 px below the horizon.
        assert!((e - (-30.0f64 / FOCAL_PX).atan()).abs() < 1e-9);
        assert!((dz - d * e.tan()).abs() < 1e-12);
    }

    #[test]
    fn box_direction_follows_the_view_and_the_pixel() {
        // The right edge of view 15 (heading 90°) is 37.6° further right.
        let ([h, ..], _) = place_detection(15, [630.0, 230.0, 640.0, 250.0], 1.5);
        let want = 90f64.to_radians() + (315.0f64 / FOCAL_PX).atan();
        assert!((h - want).abs() < 1e-9);
        // A box above the horizon gets the default distance.
        let (g, default) = place_detection(24, [300.0, 10.0, 340.0, 100.0], 1.5);
        assert!(default && g[2] == DEFAULT_DIST_M && g[1] > 0.0);
        // Looking down (row 0) the centre pixel is 30° below the horizon.
        let (g, default) = place_detection(0, [319.0, 239.0, 321.0, 241.0], 1.5);
        assert!((g[1] + 30f64.to_radians()).abs() < 1e-3 && !default);
        assert!(
            (g[2] - 1.5 / 30f64.to_radians().tan()).abs() < 0.02,
            "{}",
            g[2]
        );
    }
}
