//! The navigator loop: frozen, argmax GridMM inference with DART test-time control.
//!
//! Data flows one way per decision step (upstream `GMapNavAgent.rollout`):
//! observation ([`vln_observe`]) → graph map and slot memory ([`GraphMap`], [`dart::SlotMemory`])
//! → GridMM panorama + navigation ([`gridmm`]) → DART anti-loop ([`dart::AntiLoop`]) → argmax →
//! move along the explored-graph path. The text is encoded once per episode
//! ([`Navigator::encode_text`]) so that variants can share it.
//!
//! Episodes run through the model one at a time ([`Navigator::run`]) or in lockstep batches
//! ([`Navigator::run_batch`]): every step, the batch's panorama and navigation calls are one
//! padded model call each, and all per-episode state (graph map, slot memory, anti-loop) stays
//! per episode. Upstream's grid relevance takes the max over *padded* text tokens, so only
//! instructions of one length share a batch ([`lockstep_groups`]); padding of graph nodes,
//! local tokens and grid cells is masked, so a batch gives each episode batch 1's actions.

mod batch;
pub mod env;
pub mod graph_map;
pub mod package;
pub mod room_match;
mod step;
pub mod stop_head;
pub mod text_match;

pub use batch::lockstep_groups;

pub use graph_map::{GraphMap, NodeEmbeds};
pub use package::{ModelPackage, PackageError};
pub use stop_head::StopHead;

use candle_core::{DType, Device, IndexOp, Tensor};
use dart::{AntiLoop, AntiLoopCounters, AntiLoopState, DartConfig, SlotMemory};
use env::{Extent, GRID_CELLS};
use gridmm::{
    GridFeatures, GridItem, GridMM, GridPatches, NavigationInputs, PanoramaInputs, TextContext,
};
use std::time::Instant;
use vln_observe::{Observation, ObservationSource};
use vln_scans::{Scan, ScanSet};
use vln_tasks::{tokenize::InstructionTokenizer, Episode};
use vln_text::TextFeatures;

/// An episode's failure, naming the episode. The sources are boxed so that the
/// `Result<_, NavError>` every step returns stays small (clippy's `result_large_err`).
#[derive(Debug, thiserror::Error)]
pub enum NavError {
    #[error("{instr_id}: {source}")]
    Model {
        instr_id: String,
        source: Box<gridmm::GridMMError>,
    },
    #[error("{instr_id}: {source}")]
    Tensor {
        instr_id: String,
        source: Box<candle_core::Error>,
    },
    #[error("{instr_id}: observation: {source}")]
    Observe {
        instr_id: String,
        source: Box<vln_observe::ObserveError>,
    },
    #[error("{instr_id}: {source}")]
    Scan {
        instr_id: String,
        source: Box<vln_scans::ScanError>,
    },
    #[error("{instr_id}: DART: {source}")]
    Dart {
        instr_id: String,
        source: Box<dart::DartError>,
    },
    #[error("{instr_id}: {msg}")]
    Input { instr_id: String, msg: String },
    #[error("{instr_id}: {source}")]
    Text {
        instr_id: String,
        source: Box<vln_text::TextError>,
    },
}

impl NavError {
    /// `map_err` adapter: a model error of episode `instr_id`.
    fn model(instr_id: &str) -> impl Fn(gridmm::GridMMError) -> NavError + Copy + '_ {
        move |source| NavError::Model {
            instr_id: instr_id.to_string(),
            source: Box::new(source),
        }
    }

    /// `map_err` adapter: a tensor error of episode `instr_id`.
    fn tensor(instr_id: &str) -> impl Fn(candle_core::Error) -> NavError + Copy + '_ {
        move |source| NavError::Tensor {
            instr_id: instr_id.to_string(),
            source: Box::new(source),
        }
    }
}

/// Settings of the loop (upstream `max_action_len`, `max_instr_len`) and the DART controls.
#[derive(Debug, Clone)]
pub struct NavConfig {
    pub max_action_len: usize,
    pub max_instr_len: usize,
    pub dart: DartConfig,
    /// The [STOP] row of the node position features (a property of the trained model).
    pub stop_pos: env::StopPosFeature,
    /// Column ranges `[start, end)` of the observed view feature that hold sentence embeddings
    /// (a caption); each gets [`text_match::MATCH_COLS`] columns of its match with the
    /// instruction appended (a property of the trained model; empty = none).
    pub view_text_match: Vec<[usize; 2]>,
    /// Column ranges `[start, end)` of the observed view feature that hold a room one-hot; each
    /// gets [`room_match::ROOM_MATCH_COLS`] columns saying where the instruction names that
    /// room, appended after the text-match columns (a property of the trained model; empty =
    /// none).
    pub view_room_match: Vec<[usize; 2]>,
    /// Each [`NavConfig::view_text_match`] range also gets [`text_match::PROFILE_COLS`]
    /// columns of its match with the middle of the instruction, appended last (a property of
    /// the trained model).
    pub view_text_profile: bool,
    /// Decoding: STOP wherever STOP's probability reaches this, even where a node scores
    /// higher (a property of the trained model, chosen on val seen; `None` = upstream's plain
    /// argmax). Applied after DART's anti-loop; never during training's own action choice.
    pub stop_threshold: Option<f32>,
    /// Decoding: end the episode (moving to the visited node with the best STOP probability, as
    /// at the decision limit) once this many decisions have passed without a new best STOP
    /// probability (`None` = upstream: only STOP or the limit end it). Chosen on val seen;
    /// never during training's own action choice.
    pub stop_patience: Option<usize>,
    /// Decoding: before the argmax, each node's probability (after DART's anti-loop) drops by
    /// this much per metre of the explored-graph walk from the current node to it; STOP, which
    /// walks nowhere, keeps its own. Far jumps back to old frontier nodes are what lengthens
    /// the paths of a navigator that acts on the whole graph (SPL). `None` = upstream. Chosen
    /// on val seen; never during training's own action choice.
    pub distance_penalty: Option<f32>,
    /// Decoding: STOP wherever the STOP critic ([`StopHead`], [`Navigator::stop_head`]) gives
    /// stopping here at least this probability of success, and end the episode here
    /// ([`StopReason::Critic`]: no relocation to the best-STOP node, which walked away from the
    /// critic's place and lost SPL on val seen). `None` = the navigator's own STOP score only.
    /// Chosen on val seen; never during training.
    pub stop_head: Option<f32>,
}

impl NavConfig {
    /// Every setting as text, for run ids that guard resumed journals. It is the derived
    /// `Debug` of the fields that existed first; later fields are appended only when set, so
    /// journals written before they existed still resume.
    pub fn fingerprint(&self) -> String {
        let NavConfig {
            max_action_len,
            max_instr_len,
            dart,
            stop_pos,
            view_text_match,
            view_room_match,
            view_text_profile,
            stop_threshold,
            stop_patience,
            distance_penalty,
            stop_head,
        } = self;
        let mut s = format!(
            "NavConfig {{ max_action_len: {max_action_len:?}, max_instr_len: {max_instr_len:?}, \
             dart: {dart:?}, stop_pos: {stop_pos:?}, view_text_match: {view_text_match:?} }}"
        );
        if !view_room_match.is_empty() {
            s.push_str(&format!(" view_room_match: {view_room_match:?}"));
        }
        if *view_text_profile {
            s.push_str(" view_text_profile: true");
        }
        if let Some(t) = stop_threshold {
            s.push_str(&format!(" stop_threshold: {t:?}"));
        }
        if let Some(k) = stop_patience {
            s.push_str(&format!(" stop_patience: {k:?}"));
        }
        if let Some(g) = distance_penalty {
            s.push_str(&format!(" distance_penalty: {g:?}"));
        }
        if let Some(p) = stop_head {
            s.push_str(&format!(" stop_head: {p:?}"));
        }
        s
    }
}

impl Default for NavConfig {
    fn default() -> Self {
        NavConfig {
            max_action_len: 15,
            max_instr_len: 200,
            dart: DartConfig::default(),
            stop_pos: env::StopPosFeature::Upstream,
            view_text_match: Vec::new(),
            view_room_match: Vec::new(),
            view_text_profile: false,
            stop_threshold: None,
            stop_patience: None,
            distance_penalty: None,
            stop_head: None,
        }
    }
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    Stop,
    NoNodeLeft,
    MaxSteps,
    /// `stop_patience` decisions passed without a new best STOP probability.
    Patience,
    /// The STOP critic (`stop_head` rule) stopped where the navigator would have walked on;
    /// the episode ends where it stands (no relocation: the critic chose this place).
    Critic,
}

/// One navigated episode.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub instr_id: String,
    /// Flattened trajectory, one viewpoint per hop, start first.
    pub path: Vec<String>,
    /// Heading/elevation after each hop (leaderboard triples), aligned with `path`.
    pub headings: Vec<(f64, f64)>,
    #[serde(rename = "predObjId", default, skip_serializing_if = "Option::is_none")]
    pub pred_obj_id: Option<String>,
    pub decisions: usize,
    pub stop_reason: StopReason,
    pub anti_loop: AntiLoopCounters,
    /// Seconds spent in this episode's model loop (text encoding excluded).
    pub seconds: f64,
    /// Wall time of each decision step, seconds.
    pub step_seconds: Vec<f64>,
}

/// Encoded instruction of one episode (shared by every variant).
pub struct EncodedText {
    pub ctx: TextContext,
    /// The same instruction encoded by each of [`Navigator::members`], in their order.
    pub members: Vec<TextContext>,
    /// Sentence embeddings of the instruction and its steps, when the model matches views
    /// against them ([`NavConfig::view_text_match`]).
    pub sub: Option<vln_text::SubInstructionEmbeddings>,
}

/// What one decision step saw and chose ([`Navigator::run_traced`]): for checking the loop
/// against a reference, and what `dart-vln eval --trace` writes.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepTrace {
    /// Where the agent stood.
    pub viewpoint: String,
    /// Graph nodes in score order (score index `j + 1` is `nodes[j]`; 0 is STOP).
    pub nodes: Vec<String>,
    /// Fused scores, −inf where not selectable.
    pub fused_logits: Vec<f32>,
    /// Softmax of the fused scores.
    pub probs: Vec<f32>,
    /// Anti-loop's penalty per score (0 where none, and everywhere when it is off).
    pub penalties: Vec<f32>,
    /// The score index taken (0 = STOP).
    pub action: usize,
    /// The STOP critic's probability that stopping here succeeds (with the `stop_head` rule).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_head: Option<f32>,
    /// The critic's input ([`stop_head::stop_features`]), kept by [`Navigator::run_collecting`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_features: Option<Vec<f32>>,
}

/// What a [`Policy`] sees at one decision step.
pub struct StepView<'s> {
    /// 0-based decision step.
    pub t: usize,
    pub cur: usize,
    pub scan: &'s Scan,
    pub episode: &'s Episode,
    /// Graph nodes in score order: score index `j + 1` is `nodes[j]` (index 0 is STOP).
    pub nodes: &'s [usize],
    pub visited: &'s [usize],
    /// `(1, 1 + nodes)` fused scores, −inf where not selectable (differentiable in training).
    pub fused_logits: &'s Tensor,
    /// REVERIE object scores `(1, M)`, object tokens from `obj_token_start`.
    pub obj_logits: Option<&'s Tensor>,
    pub obj_token_start: usize,
    pub obj_ids: &'s [String],
    pub graph: &'s GraphMap,
    /// `(1, 1 + nodes, hidden)` graph tokens after the fusion encoder, in score order
    /// (differentiable in training): what an auxiliary head on the nodes reads.
    pub gmap_embeds: &'s Tensor,
}

/// Chooses actions instead of DART's argmax (e.g. an expert or a sampler during training).
pub trait Policy {
    /// The score index to take (0 = STOP); must be selectable.
    fn choose(&mut self, step: &StepView<'_>) -> Result<usize, NavError>;
}

/// Runs episodes with one model (or an ensemble), observation source and configuration.
pub struct Navigator<'a> {
    pub model: &'a GridMM,
    /// Further models of one architecture, run beside `model` on the same observations: each
    /// keeps its own node embeddings and text encoding, and the decision reads the mean of
    /// all their fused scores (an ensemble of training seeds; a mean of logits is the
    /// normalised geometric mean of the probabilities). `model` alone gives the STOP critic
    /// its token states and a policy its graph tokens. Empty: one model.
    pub members: &'a [GridMM],
    pub scans: &'a ScanSet,
    pub observations: &'a dyn ObservationSource,
    pub tokenizer: &'a InstructionTokenizer,
    /// Required when the model takes text features (`text_feature_size > 0`).
    pub text_features: Option<&'a dyn TextFeatures>,
    pub cfg: NavConfig,
    /// The STOP critic, required by the `stop_head` decoding rule.
    pub stop_head: Option<&'a StopHead>,
}

impl<'a> Navigator<'a> {
    fn device(&self) -> &Device {
        self.model.device()
    }

    /// Tokenizes and encodes the instruction once (language encoder + cached text projections).
    pub fn encode_text(&self, ep: &Episode) -> Result<EncodedText, NavError> {
        let e = NavError::model(&ep.instr_id);
        let t = NavError::tensor(&ep.instr_id);
        let max_pos = self.model.config().max_position_embeddings;
        if self.model.config().text_feature_size > 0 {
            // The instruction comes from a frozen external encoder; no token ids are involved.
            let Some(enc) = self.text_features else {
                return Err(NavError::Input {
                    instr_id: ep.instr_id.clone(),
                    msg: "the model takes text-encoder features but no text encoder was given"
                        .into(),
                });
            };
            let feats = enc
                .features(&ep.instruction, self.cfg.max_instr_len.min(max_pos))
                .map_err(|source| NavError::Text {
                    instr_id: ep.instr_id.clone(),
                    source: Box::new(source),
                })?;
            let l = feats.dim(1).map_err(t)?;
            let masks = Tensor::ones((1, l), DType::U8, self.device()).map_err(t)?;
            let encode = |model: &GridMM| -> Result<TextContext, NavError> {
                let embeds = model.forward_text_features(&feats, &masks).map_err(e)?;
                let mut ctx = model.text_context(&embeds, &masks).map_err(e)?;
                if model.config().og_text_match {
                    ctx = ctx.with_text_features(&feats, &masks).map_err(e)?;
                }
                Ok(ctx)
            };
            let ctx = encode(self.model)?;
            let members = self.members.iter().map(encode).collect::<Result<_, _>>()?;
            let sub = if self.cfg.view_text_match.is_empty() {
                None
            } else {
                let max_len = self.cfg.max_instr_len.min(max_pos);
                Some(
                    vln_text::SubInstructionEmbeddings::encode(enc, &ep.instruction, max_len)
                        .map_err(|source| NavError::Text {
                            instr_id: ep.instr_id.clone(),
                            source: Box::new(source),
                        })?,
                )
            };
            return Ok(EncodedText { ctx, members, sub });
        }
        let ids = self
            .tokenizer
            .encode(&ep.instruction, Some(self.cfg.max_instr_len.min(max_pos)))
            .map_err(|err| NavError::Input {
                instr_id: ep.instr_id.clone(),
                msg: err.to_string(),
            })?;
        self.encode_ids(ep, &ids)
    }

    /// Navigates one episode with an already encoded instruction (DART argmax decoding).
    pub fn run(&self, ep: &Episode, text: &EncodedText) -> Result<EpisodeResult, NavError> {
        self.run_with(ep, text, None)
    }

    /// As [`Self::run`], also returning what every decision step saw and chose.
    pub fn run_traced(
        &self,
        ep: &Episode,
        text: &EncodedText,
    ) -> Result<(EpisodeResult, Vec<StepTrace>), NavError> {
        self.rollout(ep, text, None, Tracing::Decisions)
    }

    /// As [`Self::run_traced`], each decision also keeping the STOP critic's input
    /// ([`StepTrace::stop_features`]): what `dart-vln train-stop-head` learns from.
    pub fn run_collecting(
        &self,
        ep: &Episode,
        text: &EncodedText,
    ) -> Result<(EpisodeResult, Vec<StepTrace>), NavError> {
        self.rollout(ep, text, None, Tracing::WithStates)
    }

    /// Encodes tokenized instruction ids: [`Self::encode_text`]'s token path, and what a
    /// reference fixture with its own ids calls (the instruction text is not read).
    pub fn encode_ids(&self, ep: &Episode, ids: &[u32]) -> Result<EncodedText, NavError> {
        let e = NavError::model(&ep.instr_id);
        let t = NavError::tensor(&ep.instr_id);
        let vocab = self.model.config().vocab_size as u32;
        if let Some(bad) = ids.iter().find(|&&i| i >= vocab) {
            return Err(NavError::Input {
                instr_id: ep.instr_id.clone(),
                msg: format!("token id {bad} is outside the model's vocabulary ({vocab})"),
            });
        }
        let n = ids.len();
        let txt_masks = Tensor::ones((1, n), DType::U8, self.device()).map_err(t)?;
        let txt_ids = Tensor::from_vec(
            ids.iter().map(|&i| i as i64).collect::<Vec<_>>(),
            (1, n),
            self.device(),
        )
        .map_err(t)?;
        let encode = |model: &GridMM| -> Result<TextContext, NavError> {
            let embeds = model.forward_language(&txt_ids, &txt_masks).map_err(e)?;
            model.text_context(&embeds, &txt_masks).map_err(e)
        };
        let ctx = encode(self.model)?;
        let members = self.members.iter().map(encode).collect::<Result<_, _>>()?;
        Ok(EncodedText {
            ctx,
            members,
            sub: None,
        })
    }

    /// As [`Self::run`], with actions chosen by `policy` when given (DART's anti-loop is then
    /// not applied; the memory controls still are).
    pub fn run_with<'p>(
        &self,
        ep: &Episode,
        text: &EncodedText,
        policy: Option<&mut (dyn Policy + 'p)>,
    ) -> Result<EpisodeResult, NavError> {
        Ok(self.rollout(ep, text, policy, Tracing::Off)?.0)
    }

    /// One episode through [`Rollout`], with its per-step trace when `trace` is set.
    fn rollout<'p>(
        &self,
        ep: &Episode,
        text: &EncodedText,
        policy: Option<&mut (dyn Policy + 'p)>,
        tracing: Tracing,
    ) -> Result<(EpisodeResult, Vec<StepTrace>), NavError> {
        let scan = self.scans.get(&ep.scan).map_err(|source| NavError::Scan {
            instr_id: ep.instr_id.clone(),
            source: Box::new(source),
        })?;
        let mut r = Rollout::new(self, ep, &scan, text)?;
        r.policy = policy;
        r.trace = (tracing != Tracing::Off).then(Vec::new);
        r.collect_states = tracing == Tracing::WithStates;
        r.run()
    }
}

/// What a rollout records per decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Tracing {
    Off,
    Decisions,
    WithStates,
}

/// Per-episode state of the loop.
struct Rollout<'n, 'a, 'p> {
    nav: &'n Navigator<'a>,
    policy: Option<&'n mut (dyn Policy + 'p)>,
    ep: &'n Episode,
    scan: &'n Scan,
    text: &'n EncodedText,
    gmap: GraphMap,
    /// Node embeddings of `model`, then of each of [`Navigator::members`].
    embeds: Vec<NodeEmbeds>,
    memory: SlotMemory,
    patches: Option<GridPatches>,
    extent: Extent,
    anti_loop: AntiLoop,
    loop_state: AntiLoopState<usize>,
    counters: AntiLoopCounters,
    cur: usize,
    heading: f64,
    elevation: f64,
    path: Vec<usize>,
    headings: Vec<(f64, f64)>,
    /// Per-step record, kept only by [`Navigator::run_traced`].
    trace: Option<Vec<StepTrace>>,
    /// Whether traced decisions keep the STOP critic's input.
    collect_states: bool,
    /// The navigator's best STOP probability at the decisions so far, the metres walked along
    /// `path` and the instruction's words (critic inputs, kept as the episode goes).
    best_stop_prob: f32,
    walked: f64,
    instr_words: usize,
    /// The instruction-match summary of the views at the current viewpoint (critic input).
    here_match: [f32; text_match::HERE_COLS],
    /// The rooms the instruction names, for models with room-match columns.
    rooms: Option<room_match::RoomMentions>,
}

impl<'n, 'a, 'p> Rollout<'n, 'a, 'p> {
    fn new(
        nav: &'n Navigator<'a>,
        ep: &'n Episode,
        scan: &'n Scan,
        text: &'n EncodedText,
    ) -> Result<Self, NavError> {
        if text.members.len() != nav.members.len() {
            return Err(NavError::Input {
                instr_id: ep.instr_id.clone(),
                msg: format!(
                    "the instruction was encoded for {} ensemble members, the navigator has {}",
                    text.members.len(),
                    nav.members.len()
                ),
            });
        }
        if nav.cfg.stop_head.is_some() && nav.stop_head.is_none() {
            return Err(NavError::Input {
                instr_id: ep.instr_id.clone(),
                msg: "the stop_head decoding rule is set but no STOP critic was given".into(),
            });
        }
        let start = scan.index_of(ep.start()).map_err(|source| NavError::Scan {
            instr_id: ep.instr_id.clone(),
            source: Box::new(source),
        })?;
        let memory =
            SlotMemory::new(nav.observations.grid_dim(), &nav.cfg.dart).map_err(|source| {
                NavError::Dart {
                    instr_id: ep.instr_id.clone(),
                    source: Box::new(source),
                }
            })?;
        // The simulator snaps the start heading to the nearest of the 12 view columns.
        let (heading, elevation) = env::view_angles(env::view_index(ep.heading, 0.0));
        Ok(Rollout {
            nav,
            policy: None,
            ep,
            scan,
            text,
            gmap: GraphMap::new(start),
            embeds: (0..=nav.members.len())
                .map(|_| NodeEmbeds::default())
                .collect(),
            memory,
            patches: None,
            extent: Extent::default(),
            anti_loop: AntiLoop::from_config(&nav.cfg.dart),
            loop_state: AntiLoopState::new(),
            counters: AntiLoopCounters::default(),
            cur: start,
            heading,
            elevation,
            path: vec![start],
            headings: vec![(heading, elevation)],
            trace: None,
            collect_states: false,
            best_stop_prob: 0.0,
            walked: 0.0,
            instr_words: ep.instruction.split_whitespace().count(),
            here_match: [0.0; text_match::HERE_COLS],
            rooms: (!nav.cfg.view_room_match.is_empty())
                .then(|| room_match::RoomMentions::of(&ep.instruction)),
        })
    }

    fn t_err(&self, source: candle_core::Error) -> NavError {
        NavError::Tensor {
            instr_id: self.ep.instr_id.clone(),
            source: Box::new(source),
        }
    }

    fn m_err(&self, source: gridmm::GridMMError) -> NavError {
        NavError::Model {
            instr_id: self.ep.instr_id.clone(),
            source: Box::new(source),
        }
    }

    fn pos(&self, vp: usize) -> [f64; 3] {
        let p = self.scan.viewpoint(vp).pos;
        [p.x, p.y, p.z]
    }

    /// Runs the episode; the trace is empty unless [`Self::trace`] was set.
    fn run(mut self) -> Result<(EpisodeResult, Vec<StepTrace>), NavError> {
        let t_start = Instant::now();
        let mut reason = StopReason::MaxSteps;
        let mut step_seconds = Vec::new();
        for t in 0..self.nav.cfg.max_action_len {
            let t_step = Instant::now();
            let outcome = self.step(t)?;
            step_seconds.push(t_step.elapsed().as_secs_f64());
            match outcome {
                Step::Move(target) => self.move_to(target),
                Step::End(r) => {
                    reason = r;
                    break;
                }
            }
        }
        let seconds = t_start.elapsed().as_secs_f64();
        let trace = self.trace.take().unwrap_or_default();
        Ok((self.finish(reason, step_seconds, seconds), trace))
    }

    /// Ends the episode: go to the visited node with the best stop probability (upstream's
    /// STOP relocation; not after the critic's stop) and report. One decision per entry of `step_seconds`.
    fn finish(mut self, reason: StopReason, step_seconds: Vec<f64>, seconds: f64) -> EpisodeResult {
        let mut pred = None;
        if reason == StopReason::Critic {
            pred = self.gmap.grounded_at(self.cur);
        } else if let Some((best, og)) = self.gmap.best_stop() {
            pred = og;
            if best != self.cur {
                self.move_to(best);
            }
        }
        let vp = |i: &usize| self.scan.viewpoint(*i).id.clone();
        EpisodeResult {
            instr_id: self.ep.instr_id.clone(),
            path: self.path.iter().map(vp).collect(),
            headings: self.headings.clone(),
            pred_obj_id: pred,
            decisions: step_seconds.len(),
            stop_reason: reason,
            anti_loop: self.counters,
            seconds,
            step_seconds,
        }
    }
}

/// What one decision step decided.
enum Step {
    Move(usize),
    End(StopReason),
}

impl<'n, 'a, 'p> Rollout<'n, 'a, 'p> {
    /// Moves along the explored-graph path to `target`, recording one viewpoint per hop and the
    /// view heading the simulator would face on arrival.
    fn move_to(&mut self, target: usize) {
        let hops = self.gmap.path(self.cur, target);
        self.loop_state
            .record_move(&self.gmap.graph, &self.cur, &target);
        let mut prev = self.cur;
        for &h in &hops {
            let view = self
                .scan
                .candidates(prev)
                .into_iter()
                .find(|c| c.viewpoint == h)
                .map(|c| c.view);
            let (hd, el) = view
                .map(env::view_angles)
                .unwrap_or((self.heading, self.elevation));
            self.heading = hd;
            self.elevation = el;
            self.walked += self.scan.distance(prev, h);
            self.path.push(h);
            self.headings.push((hd, el));
            prev = h;
        }
        self.cur = target;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprint_keeps_the_ids_of_runs_made_before_the_stop_threshold() {
        let mut c = NavConfig::default();
        // What `format!("{:?}", cfg)` gave before the field existed (run ids hashed it).
        let old = format!(
            "NavConfig {{ max_action_len: 15, max_instr_len: 200, dart: {:?}, stop_pos: Upstream, \
             view_text_match: [] }}",
            c.dart
        );
        assert_eq!(c.fingerprint(), old);
        c.stop_threshold = Some(0.25);
        assert_ne!(c.fingerprint(), old);
        assert!(c.fingerprint().ends_with("stop_threshold: 0.25"));
    }
}
