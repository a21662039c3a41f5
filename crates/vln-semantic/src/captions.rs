//! The two image-derived text files and their one reader each: per-view BLIP captions with
//! DETR detections (`captions/<scan>.json`) and the Matterport3D room label of every viewpoint
//! (`rooms/vp2room_label.json`). Both are parsed into typed records and validated here, so the
//! cache builder never sees a string where a number belongs; every error names the file and
//! the item (viewpoint, view, detection).

use crate::SemanticError;
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use vln_scans::NUM_VIEWS;

/// The 80 COCO classes DETR predicts, in the order of the class-bag columns.
pub const COCO_CLASSES: [&str; 80] = [
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
];

/// Number of Matterport3D region classes (`label_index` 0..30 of the rooms file).
pub const NUM_ROOMS: usize = 30;

/// One DETR detection in one view.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Index into [`COCO_CLASSES`].
    pub class: usize,
    /// `x1, y1, x2, y2` in pixels of the 640×480 view.
    pub bbox: [f32; 4],
    pub confidence: f32,
    /// BLIP caption of the crop.
    pub caption: String,
}

/// What the caption file says about one view.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ViewText {
    /// BLIP caption of the whole view.
    pub caption: String,
    pub detections: Vec<Detection>,
}

#[derive(Deserialize)]
struct RawView {
    global_cap: String,
    #[serde(default)]
    dense_cap: Vec<RawDet>,
}

#[derive(Deserialize)]
struct RawDet {
    obj_class: String,
    coordinates: String,
    confidence: serde_json::Value,
    caption: String,
}

/// The captions of one scan: viewpoint id → its 36 views (view index as in
/// `vln_scans::geometry`).
#[derive(Debug, Clone, Default)]
pub struct ScanCaptions {
    pub path: PathBuf,
    pub viewpoints: HashMap<String, Vec<ViewText>>,
}

impl ScanCaptions {
    /// Reads and validates `captions/<scan>.json`.
    pub fn load(path: &Path) -> Result<Self, SemanticError> {
        let raw: BTreeMap<String, BTreeMap<String, RawView>> = vln_data::io::read_json(path)
            .map_err(|e| SemanticError::Malformed {
                path: path.to_path_buf(),
                msg: e.to_string(),
            })?;
        let bad = |msg: String| SemanticError::Malformed {
            path: path.to_path_buf(),
            msg,
        };
        let class_ix: HashMap<&str, usize> = COCO_CLASSES
            .iter()
            .enumerate()
            .map(|(i, c)| (*c, i))
            .collect();
        let mut viewpoints = HashMap::with_capacity(raw.len());
        for (vp, views) in raw {
            let mut out = vec![ViewText::default(); NUM_VIEWS];
            let mut seen = [false; NUM_VIEWS];
            for (k, v) in views {
                let ix: usize =
                    k.parse().ok().filter(|&i| i < NUM_VIEWS).ok_or_else(|| {
                        bad(format!("viewpoint {vp}: view key {k:?} is not 0..35"))
                    })?;
                seen[ix] = true;
                let mut dets = Vec::with_capacity(v.dense_cap.len());
                for (j, d) in v.dense_cap.into_iter().enumerate() {
                    let item = || format!("viewpoint {vp}, view {ix}, detection {j}");
                    let class = *class_ix.get(d.obj_class.as_str()).ok_or_else(|| {
                        bad(format!("{}: unknown COCO class {:?}", item(), d.obj_class))
                    })?;
                    let nums: Vec<f32> = d
                        .coordinates
                        .split_whitespace()
                        .map(str::parse::<f32>)
                        .collect::<Result<_, _>>()
                        .map_err(|_| bad(format!("{}: coordinates {:?}", item(), d.coordinates)))?;
                    let bbox: [f32; 4] = nums
                        .try_into()
                        .ok()
                        .filter(|b: &[f32; 4]| {
                            b.iter().all(|x| x.is_finite()) && b[2] >= b[0] && b[3] >= b[1]
                        })
                        .ok_or_else(|| {
                            bad(format!(
                                "{}: coordinates {:?} are not x1 y1 x2 y2",
                                item(),
                                d.coordinates
                            ))
                        })?;
                    let confidence = match &d.confidence {
                        serde_json::Value::String(s) => s.parse::<f32>().ok(),
                        serde_json::Value::Number(n) => n.as_f64().map(|x| x as f32),
                        _ => None,
                    }
                    .filter(|c| (0.0..=1.0).contains(c))
                    .ok_or_else(|| {
                        bad(format!(
                            "{}: confidence {} is not in 0..1",
                            item(),
                            d.confidence
                        ))
                    })?;
                    dets.push(Detection {
                        class,
                        bbox,
                        confidence,
                        caption: d.caption,
                    });
                }
                out[ix] = ViewText {
                    caption: v.global_cap,
                    detections: dets,
                };
            }
            if let Some(ix) = seen.iter().position(|s| !s) {
                return Err(bad(format!(
                    "viewpoint {vp}: view {ix} missing (expected 36 views)"
                )));
            }
            viewpoints.insert(vp, out);
        }
        Ok(ScanCaptions {
            path: path.to_path_buf(),
            viewpoints,
        })
    }

    /// The 36 views of `vp`, or an error naming the file and the viewpoint.
    pub fn views(&self, vp: &str) -> Result<&[ViewText], SemanticError> {
        self.viewpoints
            .get(vp)
            .map(Vec::as_slice)
            .ok_or_else(|| SemanticError::Malformed {
                path: self.path.clone(),
                msg: format!("no captions for viewpoint {vp}"),
            })
    }
}

#[derive(Deserialize)]
struct RawRooms {
    pano_info: BTreeMap<String, BTreeMap<String, RawRoom>>,
}

#[derive(Deserialize)]
struct RawRoom {
    label_index: i64,
}

/// Room label per viewpoint: `scan → vp → label index` (0..[`NUM_ROOMS`]), `None` where the
/// file says "no label".
#[derive(Debug, Clone, Default)]
pub struct RoomLabels {
    pub path: PathBuf,
    rooms: HashMap<String, HashMap<String, Option<u8>>>,
}

/// The region class names of `label_index` 0..30, as the rooms file's `label_info` gives them
/// (shortened to their first words).
pub const ROOM_NAMES: [&str; NUM_ROOMS] = [
    "bathroom",
    "bedroom",
    "closet",
    "dining room",
    "entryway",
    "family room",
    "garage",
    "hallway",
    "library",
    "laundry room",
    "kitchen",
    "living room",
    "meeting room",
    "lounge",
    "office",
    "porch",
    "rec room",
    "stairs",
    "toilet",
    "utility room",
    "tv room",
    "gym",
    "outdoor",
    "balcony",
    "other room",
    "bar",
    "classroom",
    "dining booth",
    "spa",
    "junk",
];

impl RoomLabels {
    /// Reads and validates `rooms/vp2room_label.json`.
    pub fn load(path: &Path) -> Result<Self, SemanticError> {
        let raw: RawRooms =
            vln_data::io::read_json(path).map_err(|e| SemanticError::Malformed {
                path: path.to_path_buf(),
                msg: e.to_string(),
            })?;
        let mut rooms = HashMap::with_capacity(raw.pano_info.len());
        for (scan, vps) in raw.pano_info {
            let mut m = HashMap::with_capacity(vps.len());
            for (vp, r) in vps {
                let ix = match r.label_index {
                    i if (0..NUM_ROOMS as i64).contains(&i) => Some(i as u8),
                    -1 => None,
                    i => {
                        return Err(SemanticError::Malformed {
                            path: path.to_path_buf(),
                            msg: format!("scan {scan}, viewpoint {vp}: label_index {i} is not -1 or 0..{NUM_ROOMS}"),
                        })
                    }
                };
                m.insert(vp, ix);
            }
            rooms.insert(scan, m);
        }
        Ok(RoomLabels {
            path: path.to_path_buf(),
            rooms,
        })
    }

    /// The room label of `vp`: `Ok(None)` for "no label", an error if the file lacks the
    /// viewpoint.
    pub fn room(&self, scan: &str, vp: &str) -> Result<Option<u8>, SemanticError> {
        self.rooms
            .get(scan)
            .and_then(|m| m.get(vp))
            .copied()
            .ok_or_else(|| SemanticError::Malformed {
                path: self.path.clone(),
                msg: format!("no room label for scan {scan}, viewpoint {vp}"),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn views_json(det: &str) -> String {
        let mut v: Vec<String> = (0..36)
            .map(|k| format!("\"{k}\": {{\"global_cap\": \"view {k}\", \"dense_cap\": []}}"))
            .collect();
        v[5] = format!("\"5\": {{\"global_cap\": \"a kitchen\", \"dense_cap\": [{det}]}}");
        format!("{{\"vpA\": {{{}}}}}", v.join(","))
    }

    #[test]
    fn a_caption_file_is_read_into_typed_views() {
        let d = tempfile::tempdir().unwrap();
        let det = r#"{"obj_class": "oven", "coordinates": "10 20 110 220", "confidence": "0.9", "caption": "a white oven"}"#;
        let p = write(d.path(), "s.json", &views_json(det));
        let c = ScanCaptions::load(&p).unwrap();
        let v = c.views("vpA").unwrap();
        assert_eq!(v.len(), 36);
        assert_eq!(v[5].caption, "a kitchen");
        assert_eq!(v[5].detections[0].class, 69);
        assert_eq!(COCO_CLASSES[69], "oven");
        assert_eq!(v[5].detections[0].bbox, [10.0, 20.0, 110.0, 220.0]);
        assert!((v[5].detections[0].confidence - 0.9).abs() < 1e-6);
        assert_eq!(v[0].caption, "view 0");
        let e = c.views("vpB").unwrap_err().to_string();
        assert!(e.contains("vpB") && e.contains("s.json"), "{e}");
    }

    #[test]
    fn garbled_caption_items_are_named() {
        let d = tempfile::tempdir().unwrap();
        for (det, want) in [
            (
                r#"{"obj_class": "unicorn", "coordinates": "1 2 3 4", "confidence": "0.5", "caption": "x"}"#,
                "unknown COCO class \"unicorn\"",
            ),
            (
                r#"{"obj_class": "oven", "coordinates": "1 2 3", "confidence": "0.5", "caption": "x"}"#,
                "coordinates \"1 2 3\"",
            ),
            (
                r#"{"obj_class": "oven", "coordinates": "1 2 3 4", "confidence": "high", "caption": "x"}"#,
                "confidence \"high\"",
            ),
        ] {
            let p = write(d.path(), "g.json", &views_json(det));
            let e = ScanCaptions::load(&p).unwrap_err().to_string();
            assert!(
                e.contains("g.json")
                    && e.contains("viewpoint vpA, view 5, detection 0")
                    && e.contains(want),
                "{e}"
            );
        }
        let mut text = views_json("");
        text = text.replace(
            "\"7\": {\"global_cap\": \"view 7\", \"dense_cap\": []},",
            "",
        );
        let p = write(d.path(), "m.json", &text);
        let e = ScanCaptions::load(&p).unwrap_err().to_string();
        assert!(e.contains("viewpoint vpA: view 7 missing"), "{e}");
        let p = write(d.path(), "t.json", &views_json("")[..300]);
        let e = ScanCaptions::load(&p).unwrap_err().to_string();
        assert!(e.contains("t.json") && e.contains("line"), "{e}");
    }

    #[test]
    fn room_labels_are_read_and_unknown_viewpoints_named() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "r.json",
            r#"{"label_info": {}, "pano_info": {"S": {"a": {"label_index": 10}, "b": {"label_index": -1}}}}"#,
        );
        let r = RoomLabels::load(&p).unwrap();
        assert_eq!(r.room("S", "a").unwrap(), Some(10));
        assert_eq!(ROOM_NAMES[10], "kitchen");
        assert_eq!(r.room("S", "b").unwrap(), None);
        let e = r.room("S", "c").unwrap_err().to_string();
        assert!(
            e.contains("scan S, viewpoint c") && e.contains("r.json"),
            "{e}"
        );
        let p = write(
            d.path(),
            "r2.json",
            r#"{"pano_info": {"S": {"a": {"label_index": 31}}}}"#,
        );
        let e = RoomLabels::load(&p).unwrap_err().to_string();
        assert!(e.contains("scan S, viewpoint a: label_index 31"), "{e}");
    }
}
