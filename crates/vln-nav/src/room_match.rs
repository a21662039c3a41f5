//! Room–instruction match columns, appended to every view feature when a model asks for them
//! ([`crate::NavConfig::view_room_match`]).
//!
//! Why: R2R instructions name rooms ("go into the kitchen, then stop in the bedroom") and the
//! caption setting labels every viewpoint, and the room a view's candidate leads into, with its
//! Matterport3D region class (scene annotations, not image features). With the instruction-match
//! columns the room one-hots added +6.6 SR on val unseen: the model learns to tie room words to
//! rooms through attention from 14 k instructions. These columns say it directly: whether the
//! instruction names the view's room at all, in its first step, or in its last (the goal).
//!
//! The words are a fixed list per region class, written here: a hand-made lexicon rather than
//! an embedding match because the class names are single common words whose synonyms in R2R are
//! few ("hallway", "hall", "corridor"), and a word test needs no text encoder at run time.

use vln_observe::Observation;

/// Region classes of the rooms file (`label_index` 0..30).
pub const ROOM_CLASSES: usize = 30;

/// Columns appended per matched one-hot range: the view's room is named anywhere in the
/// instruction, in its first sub-instruction, in its last.
pub const ROOM_MATCH_COLS: usize = 3;

/// Words (lower case; a phrase is matched word by word) that name each region class, in the
/// rooms file's `label_index` order. "other room" and "junk" have none.
const ROOM_WORDS: [&[&str]; ROOM_CLASSES] = [
    &["bathroom", "bath", "restroom", "washroom", "shower"],
    &["bedroom", "bed"],
    &["closet", "wardrobe"],
    &["dining", "dinner"],
    &["entryway", "foyer", "lobby", "entrance", "front door"],
    &["family room"],
    &["garage"],
    &["hallway", "hall", "corridor"],
    &["library"],
    &["laundry", "mudroom", "washer", "dryer"],
    &["kitchen"],
    &["living room"],
    &["meeting", "conference"],
    &["lounge"],
    &["office", "study"],
    &["porch", "patio", "deck", "terrace", "driveway"],
    &["game room", "pool table", "billiard", "billiards"],
    &["stairs", "staircase", "stairway", "stair", "steps"],
    &["toilet"],
    &["utility", "tool"],
    &["tv", "theater", "theatre", "television"],
    &["gym", "exercise", "workout"],
    &["yard", "garden", "grass", "lawn"],
    &["balcony"],
    &[],
    &["bar"],
    &["classroom"],
    &["booth"],
    &["spa", "sauna", "jacuzzi"],
    &[],
];

/// Which region classes an instruction names, and where: per class `[anywhere, first step,
/// last step]` as 0/1.
#[derive(Debug, Clone, PartialEq)]
pub struct RoomMentions {
    per_class: Vec<[f32; ROOM_MATCH_COLS]>,
}

/// Lower-case words of `text`, punctuation stripped, a trailing plural "s" dropped ("stairs"
/// is listed as it is).
fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect()
}

fn names(words: &[String], phrase: &str) -> bool {
    let p: Vec<&str> = phrase.split(' ').collect();
    let same = |w: &str, q: &str| w == q || w.strip_suffix('s') == Some(q);
    words
        .windows(p.len())
        .any(|win| win.iter().zip(&p).all(|(w, q)| same(w, q)))
}

impl RoomMentions {
    /// The mentions in `instruction`, its steps split as the instruction-match columns split
    /// them ([`vln_text::sub_instructions`]).
    pub fn of(instruction: &str) -> Self {
        let steps: Vec<Vec<String>> = vln_text::sub_instructions(instruction)
            .iter()
            .map(|s| words(s))
            .collect();
        let all = words(instruction);
        let in_step = |k: Option<&Vec<String>>, ws: &[&str]| match k {
            Some(step) => ws.iter().any(|w| names(step, w)) as u8 as f32,
            None => 0.0,
        };
        let per_class = ROOM_WORDS
            .iter()
            .map(|ws| {
                [
                    ws.iter().any(|w| names(&all, w)) as u8 as f32,
                    in_step(steps.first(), ws),
                    in_step(steps.last(), ws),
                ]
            })
            .collect();
        RoomMentions { per_class }
    }

    /// The columns of a view whose room one-hot is `onehot` (zeros where it names no room).
    pub fn columns(&self, onehot: &[f32]) -> [f32; ROOM_MATCH_COLS] {
        match onehot.iter().position(|&v| v > 0.5) {
            Some(k) if k < self.per_class.len() => self.per_class[k],
            _ => [0.0; ROOM_MATCH_COLS],
        }
    }
}

/// Appends the match columns of each one-hot range of `ranges` to every view row of `obs` (the
/// view width grows by `ranges.len() · ROOM_MATCH_COLS`). Ranges lie inside the view feature
/// (checked by the caller).
pub fn append_room_columns(obs: &mut Observation, ranges: &[[usize; 2]], m: &RoomMentions) {
    obs.append_view_columns(ranges.len() * ROOM_MATCH_COLS, |row| {
        ranges
            .iter()
            .flat_map(|&[a, b]| m.columns(&row[a..b]))
            .collect::<Vec<f32>>()
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn onehot(k: usize) -> Vec<f32> {
        let mut v = vec![0.0; ROOM_CLASSES];
        v[k] = 1.0;
        v
    }

    #[test]
    fn names_rooms_anywhere_first_and_last() {
        let m = RoomMentions::of(
            "Walk out of the bedroom and down the hall. Go past the stairs, then stop in the Kitchen.",
        );
        assert_eq!(m.columns(&onehot(1)), [1.0, 1.0, 0.0]); // bedroom: first step
        assert_eq!(m.columns(&onehot(7)), [1.0, 1.0, 0.0]); // "hall", same step
        assert_eq!(m.columns(&onehot(17)), [1.0, 0.0, 0.0]); // stairs: a middle step
        assert_eq!(m.columns(&onehot(10)), [1.0, 0.0, 1.0]); // kitchen: the last step
        assert_eq!(m.columns(&onehot(0)), [0.0, 0.0, 0.0]); // bathroom: not named
        assert_eq!(m.columns(&[0.0; ROOM_CLASSES]), [0.0; 3]); // unlabelled viewpoint
                                                               // Phrases match word by word, plurals too; parts of words do not.
        let m = RoomMentions::of("Wait by the living rooms. Cross the hallways.");
        assert_eq!(m.columns(&onehot(11)), [1.0, 1.0, 0.0]);
        assert_eq!(m.columns(&onehot(7)), [1.0, 0.0, 1.0]);
        assert_eq!(
            RoomMentions::of("a barstool").columns(&onehot(25)),
            [0.0; 3]
        );
    }

    #[test]
    fn appends_three_columns_per_range() {
        let m = RoomMentions::of("Stop in the kitchen.");
        let mut row = vec![9.0];
        row.extend(onehot(10));
        row.extend(vec![0.0; ROOM_CLASSES]);
        let dv = row.len();
        let mut obs = Observation {
            views: row.repeat(36),
            view_dim: dv,
            ..Observation::default()
        };
        append_room_columns(&mut obs, &[[1, 31], [31, 61]], &m);
        assert_eq!(obs.view_dim, dv + 6);
        assert_eq!(obs.views.len(), 36 * (dv + 6));
        assert_eq!(&obs.views[dv..dv + 6], &[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        assert_eq!(obs.views[dv + 6], 9.0);
    }

    #[test]
    fn the_classes_are_the_rooms_files() {
        assert_eq!(ROOM_CLASSES, 30);
        assert_eq!(ROOM_WORDS.len(), ROOM_CLASSES);
    }
}
