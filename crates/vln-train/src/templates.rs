//! Template episodes (`--template-train`): R2R-style episodes on paths sampled in the training
//! scans, whose instructions are written from what the data says along the path — the turn
//! before each hop, the room label of every viewpoint, and at the goal the BLIP caption and the
//! most confident DETR class of the view that faces the last hop. A hand-written speaker: no
//! learned model (a speaker would need its own training), and only training scans, so nothing
//! of a val split is seen.
//!
//! Room labels are scene annotations, not image features, as everywhere they are used.

use crate::Result;
use std::collections::BTreeMap;
use std::f64::consts::PI;
use vln_data::DataDir;
use vln_rng::Rng;
use vln_scans::{geometry, Scan, ScanSet};
use vln_semantic::captions::{RoomLabels, ScanCaptions, COCO_CLASSES, ROOM_NAMES};
use vln_tasks::Episode;

/// Hops of a sampled path (R2R's paths have 4–6).
const HOPS: std::ops::RangeInclusive<usize> = 4..=6;
/// Shortest walk of a sampled path, metres (R2R's shortest is ~5 m).
const MIN_WALK: f64 = 5.0;
/// Tries per episode before a start viewpoint with no path of [`HOPS`] hops gives up.
const TRIES: usize = 64;
/// Detections below this confidence are never named at the goal.
const MIN_CONFIDENCE: f32 = 0.5;

/// What an instruction is written from: one walk, start first.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Walk {
    /// Turn before each hop, radians, clockwise positive (Matterport's heading convention):
    /// the first relative to the start heading, the others to the previous hop's direction.
    pub turns: Vec<f64>,
    /// Room label of each viewpoint on the path (one more than `turns`).
    pub rooms: Vec<Option<u8>>,
    /// The BLIP caption of the goal view that faces the last hop.
    pub goal_caption: String,
    /// The most confident detection's COCO class in that view, if any is confident enough.
    pub goal_object: Option<&'static str>,
}

/// How a turn reads: within 35° of straight on it is no turn.
fn turn_word(rel: f64) -> Option<&'static str> {
    let d = geometry::wrap_pi(rel).to_degrees();
    match d.abs() {
        a if a < 35.0 => None,
        a if a > 145.0 => Some("turn around"),
        _ if d > 0.0 => Some("turn right"),
        _ => Some("turn left"),
    }
}

fn pick<'a>(rng: &mut Rng, words: &[&'a str]) -> &'a str {
    words[rng.below_float(words.len())]
}

/// The instruction for `walk`: clauses in walking order (turns, rooms entered), then where to
/// stop, joined with the punctuation and "then" that the sub-instruction splitter cuts at.
pub(crate) fn compose(walk: &Walk, rng: &mut Rng) -> String {
    let room = |r: Option<u8>| r.map(|r| ROOM_NAMES[r as usize]);
    let mut clauses: Vec<String> = Vec::new();
    if let Some(t) = walk.turns.first().and_then(|t| turn_word(*t)) {
        clauses.push(t.to_string());
    }
    let leaves = walk.rooms.iter().any(|r| *r != walk.rooms[0]);
    let walk_verb = pick(rng, &["walk", "go", "head"]);
    match room(walk.rooms[0]) {
        Some(r) if leaves => clauses.push(format!("{walk_verb} out of the {r}")),
        Some(r) => clauses.push(format!("{walk_verb} through the {r}")),
        None => clauses.push(format!("{walk_verb} forward")),
    }
    for i in 1..walk.rooms.len() {
        let entered = walk.rooms[i] != walk.rooms[i - 1];
        if let (true, Some(r)) = (entered, room(walk.rooms[i])) {
            let verb = pick(rng, &["go into", "enter", "walk into", "continue into"]);
            clauses.push(format!("{verb} the {r}"));
        }
        if let Some(t) = walk.turns.get(i).and_then(|t| turn_word(*t)) {
            clauses.push(t.to_string());
        }
    }
    let stop = pick(rng, &["stop", "wait", "stand"]);
    let mut last = match (walk.goal_object, room(*walk.rooms.last().unwrap_or(&None))) {
        (Some(o), _) => format!("{stop} next to the {o}"),
        (None, Some(r)) => format!("{stop} in the {r}"),
        (None, None) => stop.to_string(),
    };
    let caption = walk.goal_caption.trim().trim_end_matches('.');
    if !caption.is_empty() && rng.uniform() < 0.5 {
        last.push_str(&format!(" where you see {caption}"));
    }
    clauses.push(last);
    let mut text = String::new();
    for (i, c) in clauses.iter().enumerate() {
        if i > 0 {
            text.push_str(pick(rng, &[", ", ". ", " and ", " then "]));
        }
        text.push_str(c);
    }
    text.push('.');
    sentence_case(&text)
}

/// Upper-cases the first letter of the text and of every sentence in it.
fn sentence_case(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut up = true;
    for ch in text.chars() {
        if up && ch.is_alphabetic() {
            out.extend(ch.to_uppercase());
            up = false;
        } else {
            out.push(ch);
        }
        if ch == '.' {
            up = true;
        }
    }
    out
}

/// Hop counts from `start` over the navigation graph (breadth first; `usize::MAX` unreached).
fn hops_from(scan: &Scan, start: usize) -> Vec<usize> {
    let mut hops = vec![usize::MAX; scan.len()];
    hops[start] = 0;
    let mut queue = std::collections::VecDeque::from([start]);
    while let Some(a) = queue.pop_front() {
        for b in scan.neighbours(a) {
            if hops[b] == usize::MAX {
                hops[b] = hops[a] + 1;
                queue.push_back(b);
            }
        }
    }
    hops
}

/// A path of [`HOPS`] hops and at least [`MIN_WALK`] metres from a random start, or `None`
/// after [`TRIES`] starts.
fn sample_path(scan: &Scan, rng: &mut Rng) -> Option<Vec<usize>> {
    for _ in 0..TRIES {
        let start = rng.below_float(scan.len());
        let hops = hops_from(scan, start);
        let goals: Vec<usize> = (0..scan.len())
            .filter(|&v| HOPS.contains(&hops[v]))
            .collect();
        if goals.is_empty() {
            continue;
        }
        let goal = goals[rng.below_float(goals.len())];
        let Some(path) = scan.shortest_path(start, goal) else {
            continue;
        };
        if HOPS.contains(&(path.len() - 1)) && scan.distance(start, goal) >= MIN_WALK {
            return Some(path);
        }
    }
    None
}

/// The [`Walk`] of `path` from `heading`, read from the scan's captions and the room labels.
fn describe(
    scan: &Scan,
    captions: &ScanCaptions,
    rooms: &RoomLabels,
    path: &[usize],
    heading: f64,
) -> Result<Walk> {
    let vp = |i: usize| scan.viewpoint(path[i]);
    let mut facing = heading;
    let mut turns = Vec::with_capacity(path.len() - 1);
    for i in 1..path.len() {
        let (h, _) = geometry::heading_elevation(&vp(i - 1).pos, &vp(i).pos);
        turns.push(h - facing);
        facing = h;
    }
    let rooms = path
        .iter()
        .map(|&v| rooms.room(scan.id(), &scan.viewpoint(v).id))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    // The level view nearest the last hop's heading.
    let view = &captions.views(&vp(path.len() - 1).id)?[geometry::closest_view(facing, 0.0)];
    let goal_object = view
        .detections
        .iter()
        .filter(|d| d.confidence >= MIN_CONFIDENCE && COCO_CLASSES[d.class] != "person")
        .max_by(|a, b| a.confidence.total_cmp(&b.confidence))
        .map(|d| COCO_CLASSES[d.class]);
    Ok(Walk {
        turns,
        rooms,
        goal_caption: view.caption.clone(),
        goal_object,
    })
}

/// `n` template episodes in the scans of `own` (each scan as often as it has episodes there),
/// a function of `seed`; ids `template:<scan>:<k>`, so they never collide with R2R's. A scan
/// where [`sample_path`] finds no path gives fewer (the caller logs how many were made).
pub(crate) fn template_episodes(
    data: &DataDir,
    scans: &ScanSet,
    own: &[Episode],
    n: usize,
    seed: u64,
) -> Result<Vec<Episode>> {
    let mut per_scan: BTreeMap<&str, usize> = BTreeMap::new();
    for e in own {
        *per_scan.entry(e.scan.as_str()).or_default() += 1;
    }
    let names: Vec<&str> = per_scan.keys().copied().collect();
    let weights: Vec<f64> = per_scan.values().map(|&c| c as f64).collect();
    let mut rng = Rng::derive(seed, 0x54_45_4d_50, 0);
    let mut want: BTreeMap<&str, usize> = BTreeMap::new();
    for _ in 0..n {
        if let Some(i) = rng.categorical(&weights) {
            *want.entry(names[i]).or_default() += 1;
        }
    }
    let rooms = RoomLabels::load(&data.rooms_file())?;
    let mut out = Vec::with_capacity(n);
    for (s, (name, k)) in want.into_iter().enumerate() {
        let scan = scans.get(name)?;
        let captions = ScanCaptions::load(&data.captions_file(name))?;
        let mut rng = Rng::derive(seed, 0x54_45_4d_50, 1 + s as u64);
        for j in 0..k {
            let Some(path) = sample_path(&scan, &mut rng) else {
                break;
            };
            let heading = rng.uniform() * 2.0 * PI;
            let walk = describe(&scan, &captions, &rooms, &path, heading)?;
            let id = format!("template:{name}:{j}");
            let path: Vec<String> = path.iter().map(|&v| scan.viewpoint(v).id.clone()).collect();
            out.push(Episode {
                instr_id: id.clone(),
                scan: name.to_string(),
                path_id: id,
                goals: vec![path[path.len() - 1].clone()],
                path,
                heading,
                instruction: compose(&walk, &mut rng),
                obj_id: None,
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walk(turns: &[f64], rooms: &[Option<u8>], object: Option<&'static str>) -> Walk {
        Walk {
            turns: turns.iter().map(|d: &f64| d.to_radians()).collect(),
            rooms: rooms.to_vec(),
            goal_caption: "a kitchen with a table and chairs.".into(),
            goal_object: object,
        }
    }

    #[test]
    fn turns_read_by_side_and_size() {
        assert_eq!(turn_word(10f64.to_radians()), None);
        assert_eq!(turn_word(90f64.to_radians()), Some("turn right"));
        assert_eq!(turn_word(-90f64.to_radians()), Some("turn left"));
        // 300° clockwise is 60° to the left.
        assert_eq!(turn_word(300f64.to_radians()), Some("turn left"));
        assert_eq!(turn_word(170f64.to_radians()), Some("turn around"));
    }

    #[test]
    fn an_instruction_names_turns_rooms_and_the_goal_in_walking_order() {
        // bedroom (1) → hallway (7) → hallway → kitchen (10), a right turn at the start and a
        // left one before the last hop.
        let w = walk(
            &[90.0, 0.0, -90.0],
            &[Some(1), Some(7), Some(7), Some(10)],
            Some("dining table"),
        );
        for seed in 0..20 {
            let text = compose(&w, &mut Rng::derive(seed, 1, 2));
            let lower = text.to_lowercase();
            let at = |s: &str| lower.find(s).unwrap_or_else(|| panic!("{s:?} in {text:?}"));
            assert!(text.starts_with("Turn right"), "{text}");
            assert!(at("out of the bedroom") < at("the hallway"), "{text}");
            assert!(at("the hallway") < at("turn left"), "{text}");
            assert!(at("turn left") < at("the kitchen"), "{text}");
            assert!(at("the kitchen") < at("next to the dining table"), "{text}");
            assert!(text.ends_with('.'), "{text}");
            // Every sentence starts upper-case.
            for s in text.split(". ").skip(1) {
                assert!(s.starts_with(char::is_uppercase), "{text}");
            }
        }
        // No object: stop in the last room; no room either: a bare stop.
        let text = compose(
            &walk(&[0.0], &[Some(1), Some(1)], None),
            &mut Rng::derive(3, 1, 2),
        );
        assert!(text.contains("through the bedroom"), "{text}");
        assert!(text.contains(" in the bedroom"), "{text}");
        let text = compose(
            &walk(&[0.0], &[None, None], None),
            &mut Rng::derive(3, 1, 2),
        );
        assert!(text.contains("forward"), "{text}");
        // The caption is added in about half the instructions.
        let with = (0..200)
            .filter(|&s| compose(&w, &mut Rng::derive(s, 1, 2)).contains("where you see a kitchen"))
            .count();
        assert!((60..140).contains(&with), "{with} of 200");
    }

    #[test]
    fn template_episodes_walk_sampled_train_scan_paths_and_describe_them() {
        let data = DataDir::locate(None).expect("data folder");
        let scans = ScanSet::new(data.connectivity_dir());
        let own: Vec<Episode> = vln_tasks::load_split(&data, vln_data::Task::R2r, "train")
            .unwrap()
            .into_iter()
            .filter(|e| ["17DRP5sb8fy", "1LXtFkjw3qL"].contains(&e.scan.as_str()))
            .collect();
        let got = template_episodes(&data, &scans, &own, 40, 5).unwrap();
        assert_eq!(got.len(), 40);
        let rooms = RoomLabels::load(&data.rooms_file()).unwrap();
        for e in &got {
            assert!(
                own.iter().any(|o| o.scan == e.scan),
                "{} is a train scan",
                e.scan
            );
            assert!(e.instr_id.starts_with("template:") && e.obj_id.is_none());
            let scan = scans.get(&e.scan).unwrap();
            let ix: Vec<usize> = e.path.iter().map(|v| scan.index_of(v).unwrap()).collect();
            assert!(HOPS.contains(&(ix.len() - 1)), "{} hops", ix.len() - 1);
            assert!(ix.windows(2).all(|w| scan.connected(w[0], w[1])));
            assert!(scan.distance(ix[0], ix[ix.len() - 1]) >= MIN_WALK);
            assert_eq!(e.goals, vec![e.path.last().unwrap().clone()]);
            // A room named in the instruction (before the goal's object and caption, which
            // name COCO classes and BLIP's words) is one the path passes through.
            let lower = e.instruction.to_lowercase();
            let cut = [" next to the ", " where you see "]
                .iter()
                .filter_map(|m| lower.find(m))
                .min()
                .unwrap_or(lower.len());
            let lower = &lower[..cut];
            let on_path: Vec<&str> = e
                .path
                .iter()
                .filter_map(|v| rooms.room(&e.scan, v).unwrap())
                .map(|r| ROOM_NAMES[r as usize])
                .collect();
            for name in ROOM_NAMES {
                if lower.contains(&format!("the {name}")) {
                    assert!(on_path.contains(&name), "{name} in {:?}", e.instruction);
                }
            }
        }
        let ids = |v: &[Episode]| v.iter().map(|e| e.instruction.clone()).collect::<Vec<_>>();
        let again = template_episodes(&data, &scans, &own, 40, 5).unwrap();
        assert_eq!(ids(&got), ids(&again), "a function of the seed");
        let other = template_episodes(&data, &scans, &own, 40, 6).unwrap();
        assert_ne!(ids(&got), ids(&other));
    }

    #[test]
    fn sentence_case_capitalises_each_sentence() {
        assert_eq!(sentence_case("go. then stop."), "Go. Then stop.");
    }
}
