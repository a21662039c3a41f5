//! A tiny random GridMM navigates real scan graphs with synthetic features: every DART
//! variant must produce trajectories that the standard scorer accepts.

use candle_core::Device;
use dart::{DartConfig, Variant};
use gridmm::GridMMConfig;
use std::sync::Arc;
use vln_data::{DataDir, Task};
use vln_metrics::{score, ScoreOptions, Trajectory};
use vln_nav::{NavConfig, Navigator};
use vln_observe::synthetic::SyntheticObservations;
use vln_observe::{Observation, Rewrite};
use vln_scans::ScanSet;
use vln_tasks::tokenize::InstructionTokenizer;

fn tiny_config(obj: bool) -> GridMMConfig {
    let mut c = GridMMConfig::tiny();
    // The real tokenizer's ids need the full BERT vocabulary.
    c.vocab_size = 30522;
    c.max_position_embeddings = 128;
    if obj {
        c.obj_feat_size = 16;
    }
    c
}

/// Real episodes and scan graphs, the real tokenizer, a seeded tiny model and synthetic
/// observations of its sizes.
struct Setup {
    tok: InstructionTokenizer,
    episodes: Vec<vln_tasks::Episode>,
    scans: Arc<ScanSet>,
    model: gridmm::GridMM,
    obs: SyntheticObservations,
}

/// Every `step`-th val-unseen episode of `task`, `n` of them.
fn setup(task: Task, step: usize, n: usize) -> Setup {
    let data = DataDir::locate(None)
        .expect("benchmark data (../shared/data or DART_VLN_DATA) is required");
    let enc = vln_data::locate_text_encoder(None)
        .expect("text encoder (../shared/models/minilm-l6) is required");
    let tok = InstructionTokenizer::from_file(&enc.join("tokenizer.json")).unwrap();
    let episodes: Vec<_> = vln_tasks::load_split(&data, task, "val_unseen")
        .unwrap()
        .into_iter()
        .step_by(step)
        .take(n)
        .collect();
    let scans = Arc::new(ScanSet::new(data.connectivity_dir()));
    let cfg = tiny_config(task == Task::Reverie);
    // Seeded weights: the same random model on every run.
    let model = gridmm::bench::seeded_model(&cfg, &Device::Cpu, 5).unwrap();
    let obs = SyntheticObservations {
        scans: scans.clone(),
        view_dim: cfg.image_feat_size,
        grid_dim: cfg.grid_feat_size,
        obj_dim: (task == Task::Reverie).then_some(16),
        seed: 3,
    };
    Setup {
        tok,
        episodes,
        scans,
        model,
        obs,
    }
}

/// The navigator of `s` with loop settings `cfg`.
fn navigator(s: &Setup, cfg: NavConfig) -> Navigator<'_> {
    Navigator {
        stop_head: None,
        model: &s.model,
        members: &[],
        scans: &s.scans,
        observations: &s.obs,
        tokenizer: &s.tok,
        text_features: None,
        cfg,
    }
}

fn run_task(task: Task, n: usize) {
    let Setup {
        tok,
        episodes,
        scans,
        model,
        obs,
    } = setup(task, 97, n);
    let mut baseline_paths = None;
    let mut moved = 0.0;
    for v in Variant::ALL {
        let nav = Navigator {
            stop_head: None,
            model: &model,
            members: &[],
            scans: &scans,
            observations: &obs,
            tokenizer: &tok,
            text_features: None,
            cfg: NavConfig {
                dart: DartConfig::for_variant(v),
                ..NavConfig::default()
            },
        };
        let mut trajs = Vec::new();
        for ep in &episodes {
            let text = nav.encode_text(ep).unwrap();
            let r = nav.run(ep, &text).unwrap_or_else(|e| panic!("{v}: {e}"));
            assert!(
                r.decisions >= 1 && r.decisions <= 15,
                "{v}: {} decisions",
                r.decisions
            );
            assert_eq!(r.path[0], ep.start());
            assert_eq!(r.headings.len(), r.path.len());
            if task == Task::Reverie {
                // The grounded object, when given, is one the agent saw.
                assert!(
                    r.pred_obj_id.is_none()
                        || r.pred_obj_id.as_deref().is_some_and(|s| !s.is_empty())
                );
            }
            trajs.push(Trajectory {
                instr_id: r.instr_id,
                path: r.path,
                pred_obj_id: r.pred_obj_id,
            });
        }
        let ev = score(
            task,
            &episodes,
            &trajs,
            &scans,
            "tiny",
            &ScoreOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{v}: {e}"));
        assert_eq!(ev.summary.episodes, episodes.len());
        moved += ev.summary.steps;
        if v == Variant::Baseline {
            baseline_paths = Some(trajs.iter().map(|t| t.path.clone()).collect::<Vec<_>>());
        }
    }
    assert!(moved > 0.0, "no variant ever moved the agent");
    // Re-running the baseline gives the same trajectories (no hidden state across runs).
    let nav = Navigator {
        stop_head: None,
        model: &model,
        members: &[],
        scans: &scans,
        observations: &obs,
        tokenizer: &tok,
        text_features: None,
        cfg: NavConfig::default(),
    };
    let again: Vec<_> = episodes
        .iter()
        .map(|ep| nav.run(ep, &nav.encode_text(ep).unwrap()).unwrap().path)
        .collect();
    assert_eq!(Some(again), baseline_paths);
}

#[test]
fn r2r_every_variant_scores() {
    run_task(Task::R2r, 6);
}

#[test]
fn reverie_every_variant_scores() {
    run_task(Task::Reverie, 6);
}

/// Takes DART's argmax and records every step's fused logits.
#[derive(Default)]
struct Record(Vec<Vec<f32>>);

impl vln_nav::Policy for Record {
    fn choose(&mut self, step: &vln_nav::StepView<'_>) -> Result<usize, vln_nav::NavError> {
        let l: Vec<f32> = step.fused_logits.flatten_all().unwrap().to_vec1().unwrap();
        let best = (0..l.len())
            .max_by(|&a, &b| l[a].total_cmp(&l[b]).then(b.cmp(&a)))
            .unwrap();
        self.0.push(l);
        Ok(best)
    }
}

/// The egocentric grid is centred on the observation's `origin` when it has one (upstream
/// centres it on the viewpoint_info.json position it projects the patches from), else on the
/// connectivity pose: an origin equal to the pose changes nothing, a shifted one moves the
/// slots to other cells and so changes the logits.
#[test]
fn grid_is_centred_on_the_observation_origin() {
    let Setup {
        tok,
        episodes,
        scans,
        model,
        obs: synth,
    } = setup(Task::R2r, 211, 3);
    let logits = |shift: Option<[f64; 3]>| -> Vec<Vec<f32>> {
        // Synthetic observations whose `origin` (where the patches were placed from, as
        // upstream features give it) is the connectivity pose plus `shift`; `None` leaves it
        // unset.
        let obs = Rewrite::new(&synth, |scan: &str, vp: &str, o: &mut Observation| {
            if let Some(d) = shift {
                let s = scans.get(scan)?;
                let p = s.viewpoint(s.index_of(vp)?).pos;
                o.origin = Some([p.x + d[0], p.y + d[1], p.z + d[2]]);
            }
            Ok(())
        });
        let nav = Navigator {
            stop_head: None,
            model: &model,
            members: &[],
            scans: &scans,
            observations: &obs,
            tokenizer: &tok,
            text_features: None,
            cfg: NavConfig::default(),
        };
        let mut rec = Record::default();
        for ep in &episodes {
            let text = nav.encode_text(ep).unwrap();
            nav.run_with(ep, &text, Some(&mut rec)).unwrap();
        }
        rec.0
    };
    let pose = logits(None);
    assert!(!pose.is_empty());
    assert_eq!(
        logits(Some([0.0; 3])),
        pose,
        "origin = pose must change nothing"
    );
    let shifted = logits(Some([2.5, -1.5, 0.0]));
    assert_ne!(shifted, pose, "a shifted origin must move the grid");
}

/// `decay-prune` leaves floored slots out of the readout and changes nothing else: with a
/// floor no weight reaches (0) it is decay-only step for step; with a floor above every
/// weight (0.99 > 0.925, the largest weight of a fresh slot) it reads no slot at all, which
/// is the same as an empty grid memory.
#[test]
fn prune_removes_floored_slots_from_the_readout_only() {
    let Setup {
        tok,
        episodes,
        scans,
        model,
        obs,
    } = setup(Task::R2r, 211, 3);
    let logits = |dart: DartConfig| -> Vec<Vec<f32>> {
        let nav = Navigator {
            stop_head: None,
            model: &model,
            members: &[],
            scans: &scans,
            observations: &obs,
            tokenizer: &tok,
            text_features: None,
            cfg: NavConfig {
                dart,
                ..NavConfig::default()
            },
        };
        let mut rec = Record::default();
        for ep in &episodes {
            let text = nav.encode_text(ep).unwrap();
            nav.run_with(ep, &text, Some(&mut rec)).unwrap();
        }
        rec.0
    };
    let with_floor = |v: Variant, floor: f64| {
        let mut c = DartConfig::for_variant(v);
        c.min_mem_weight = floor;
        logits(c)
    };
    let decay = with_floor(Variant::DecayOnly, 0.0);
    assert!(!decay.is_empty());
    assert_eq!(with_floor(Variant::DecayPrune, 0.0), decay);
    let all_pruned = with_floor(Variant::DecayPrune, 0.99);
    assert_ne!(
        all_pruned, decay,
        "pruning every slot must change the readout"
    );
    // No slot read is no slot written: synthetic observations without patches.
    let empty = Rewrite::new(&obs, |_: &str, _: &str, o: &mut Observation| {
        o.patches.feats.clear();
        o.patches.xy.clear();
        o.patches.valid.clear();
        Ok(())
    });
    let nav = Navigator {
        stop_head: None,
        model: &model,
        members: &[],
        scans: &scans,
        observations: &empty,
        tokenizer: &tok,
        text_features: None,
        cfg: NavConfig {
            dart: DartConfig::for_variant(Variant::DecayOnly),
            ..NavConfig::default()
        },
    };
    let mut rec = Record::default();
    for ep in &episodes {
        let text = nav.encode_text(ep).unwrap();
        nav.run_with(ep, &text, Some(&mut rec)).unwrap();
    }
    assert_eq!(all_pruned, rec.0);
}

/// Lockstep batches give every episode batch 1's trajectory, stop reason, anti-loop counters
/// and REVERIE object, for every variant (instructions cut to 12 tokens, so that most
/// episodes share a length and batches are full).
fn lockstep_matches_batch_one(task: Task) {
    let s = setup(task, 13, 24);
    let episodes = &s.episodes;
    for v in Variant::ALL {
        let nav = navigator(
            &s,
            NavConfig {
                max_instr_len: 12,
                dart: DartConfig::for_variant(v),
                ..NavConfig::default()
            },
        );
        let texts: Vec<_> = episodes
            .iter()
            .map(|e| nav.encode_text(e).unwrap())
            .collect();
        let one: Vec<_> = episodes
            .iter()
            .zip(&texts)
            .map(|(e, t)| nav.run(e, t).unwrap())
            .collect();
        let lens: Vec<usize> = texts
            .iter()
            .map(|t| t.ctx.txt_embeds.dim(1).unwrap())
            .collect();
        let groups = vln_nav::lockstep_groups(&lens, 8);
        assert!(
            groups.iter().any(|g| g.len() == 8),
            "{v}: no full batch: {groups:?}"
        );
        let mut seen = 0;
        for g in &groups {
            let eps: Vec<_> = g.iter().map(|&i| &episodes[i]).collect();
            let ts: Vec<_> = g.iter().map(|&i| &texts[i]).collect();
            let got = nav
                .run_batch(&eps, &ts)
                .unwrap_or_else(|e| panic!("{v}: {e}"));
            assert_eq!(got.len(), g.len());
            for (r, &i) in got.iter().zip(g) {
                let want = &one[i];
                assert_eq!(r.instr_id, want.instr_id);
                assert_eq!(r.path, want.path, "{v} {}: path", r.instr_id);
                assert_eq!(r.headings, want.headings, "{v} {}", r.instr_id);
                assert_eq!(r.pred_obj_id, want.pred_obj_id, "{v} {}", r.instr_id);
                assert_eq!(r.decisions, want.decisions, "{v} {}", r.instr_id);
                assert_eq!(r.stop_reason, want.stop_reason, "{v} {}", r.instr_id);
                assert_eq!(r.anti_loop, want.anti_loop, "{v} {}", r.instr_id);
                assert_eq!(r.step_seconds.len(), r.decisions);
                seen += 1;
            }
        }
        assert_eq!(seen, episodes.len());
    }
}

#[test]
fn r2r_lockstep_batches_match_batch_one() {
    lockstep_matches_batch_one(Task::R2r);
}

#[test]
fn reverie_lockstep_batches_match_batch_one() {
    lockstep_matches_batch_one(Task::Reverie);
}

#[test]
fn lockstep_refuses_instructions_of_different_lengths() {
    let s = setup(Task::R2r, 1, 30);
    let episodes = &s.episodes;
    let nav = navigator(&s, NavConfig::default());
    let texts: Vec<_> = episodes
        .iter()
        .map(|e| nav.encode_text(e).unwrap())
        .collect();
    let len = |k: usize| texts[k].ctx.txt_embeds.dim(1).unwrap();
    let j = (1..texts.len())
        .find(|&k| len(k) != len(0))
        .expect("two lengths");
    let err = nav
        .run_batch(&[&episodes[0], &episodes[j]], &[&texts[0], &texts[j]])
        .unwrap_err()
        .to_string();
    assert!(err.contains("cannot share a batch"), "{err}");
}

/// Every episode of `s` run alone under `cfg`, with its per-step trace.
fn traced_runs(
    s: &Setup,
    cfg: NavConfig,
) -> Vec<(vln_nav::EpisodeResult, Vec<vln_nav::StepTrace>)> {
    let nav = navigator(s, cfg);
    s.episodes
        .iter()
        .map(|e| {
            let t = nav.encode_text(e).unwrap();
            nav.run_traced(e, &t).unwrap()
        })
        .collect()
}

/// The stop threshold ends an episode at the first decision whose STOP probability reaches
/// it: 0 stops every episode where it starts, one above 1 never fires, and between them every
/// episode ends no later than without it and follows the same path up to its end.
#[test]
fn stop_threshold_stops_at_the_first_decision_that_reaches_it() {
    let s = setup(Task::R2r, 53, 12);
    let run = |tau: Option<f32>| {
        traced_runs(
            &s,
            NavConfig {
                stop_threshold: tau,
                ..NavConfig::default()
            },
        )
    };
    let plain = run(None);
    for (r, _) in run(Some(0.0)) {
        assert_eq!((r.decisions, r.path.len()), (1, 1), "{}", r.instr_id);
        assert_eq!(r.stop_reason, vln_nav::StopReason::Stop);
    }
    let never = run(Some(1.5));
    for ((a, _), (b, _)) in plain.iter().zip(&never) {
        assert_eq!((&a.path, a.decisions), (&b.path, b.decisions));
    }
    // A threshold inside the range of STOP probabilities the plain run saw.
    let mut p0: Vec<f32> = plain
        .iter()
        .flat_map(|(_, tr)| tr.iter().map(|x| x.probs[0]))
        .collect();
    p0.sort_by(f32::total_cmp);
    let tau = p0[p0.len() / 2];
    let mut changed = 0;
    for ((a, ta), (b, tb)) in plain.iter().zip(&run(Some(tau))) {
        let first = ta.iter().position(|x| x.probs[0] >= tau);
        match first {
            Some(k) => {
                assert_eq!(b.decisions, k + 1, "{}", a.instr_id);
                assert_eq!(tb.last().unwrap().action, 0);
                assert_eq!(b.stop_reason, vln_nav::StopReason::Stop);
                changed += usize::from(b.decisions < a.decisions);
            }
            None => assert_eq!((&a.path, a.decisions), (&b.path, b.decisions)),
        }
        // The same decisions up to the threshold's stop.
        for (x, y) in ta.iter().zip(tb).take(b.decisions - 1) {
            assert_eq!((&x.viewpoint, x.action), (&y.viewpoint, y.action));
        }
    }
    assert!(
        changed > 0,
        "a median threshold must end some episode earlier"
    );
}

/// Stop patience ends an episode at the first decision that comes K decisions after the best
/// STOP probability so far (unless STOP, a dead end or the limit ends it first), on the
/// best-STOP node, with the same decisions before; a patience beyond the limit never fires.
#[test]
fn stop_patience_ends_k_decisions_after_the_best_stop_probability() {
    let s = setup(Task::R2r, 54, 12);
    let run = |k: Option<usize>| {
        traced_runs(
            &s,
            NavConfig {
                stop_patience: k,
                ..NavConfig::default()
            },
        )
    };
    let plain = run(None);
    for ((a, _), (b, _)) in plain
        .iter()
        .zip(&run(Some(NavConfig::default().max_action_len)))
    {
        assert_eq!((&a.path, a.decisions), (&b.path, b.decisions));
    }
    let k = 2;
    let mut ended = 0;
    for ((a, ta), (b, tb)) in plain.iter().zip(&run(Some(k))) {
        let mut best = (f32::NEG_INFINITY, 0);
        let mut fires = None;
        for (t, x) in ta.iter().enumerate() {
            if x.probs[0] > best.0 {
                best = (x.probs[0], t);
            }
            if t + 1 < a.decisions && t >= best.1 + k {
                fires = Some(t);
                break;
            }
        }
        match fires {
            Some(t) => {
                assert_eq!(b.decisions, t + 1, "{}", a.instr_id);
                assert_eq!(b.stop_reason, vln_nav::StopReason::Patience);
                ended += 1;
            }
            None => assert_eq!((&a.path, a.decisions), (&b.path, b.decisions)),
        }
        for (x, y) in ta.iter().zip(tb).take(b.decisions) {
            assert_eq!((&x.viewpoint, x.action), (&y.viewpoint, y.action));
        }
    }
    assert!(ended > 0, "a patience of {k} must end some episode earlier");
}

/// The distance penalty: at every decision the action is the first argmax of the probabilities
/// after anti-loop minus `g` per metre of the explored-graph walk to each node (the graph
/// rebuilt here from the decision nodes and their scan neighbours, as the navigator builds
/// it); STOP is never lowered, so a huge `g` stops every episode where it starts.
#[test]
fn distance_penalty_picks_the_best_probability_minus_walk() {
    let s = setup(Task::R2r, 55, 12);
    let run = |g: Option<f32>| {
        traced_runs(
            &s,
            NavConfig {
                distance_penalty: g,
                ..NavConfig::default()
            },
        )
    };
    for (r, _) in run(Some(1e6)) {
        assert_eq!((r.decisions, r.path.len()), (1, 1), "{}", r.instr_id);
        assert_eq!(r.stop_reason, vln_nav::StopReason::Stop);
    }
    let plain = run(None);
    let mut changed = 0;
    for g in [0.002f32, 0.01] {
        for (e, ((a, ta), (b, tb))) in s.episodes.iter().zip(plain.iter().zip(&run(Some(g)))) {
            let scan = s.scans.get(&e.scan).unwrap();
            let idx = |vp: &str| scan.index_of(vp).unwrap();
            // The navigator's own edge length (`GraphMap::update_graph`).
            let metres = |u: usize, v: usize| {
                let (p, q) = (scan.viewpoint(u).pos, scan.viewpoint(v).pos);
                ((q.x - p.x).powi(2) + (q.y - p.y).powi(2) + (q.z - p.z).powi(2)).sqrt()
            };
            let mut graph = dart::FloydGraph::new();
            for x in tb {
                let cur = idx(&x.viewpoint);
                for c in scan.candidates(cur) {
                    graph.add_edge(&cur, &c.viewpoint, metres(cur, c.viewpoint));
                }
                graph.update(&cur);
                let q: Vec<f32> = (0..x.probs.len())
                    .map(|j| match j {
                        0 => x.probs[0] - x.penalties[0],
                        _ => {
                            let d = graph.distance(&cur, &idx(&x.nodes[j - 1])).unwrap();
                            x.probs[j] - x.penalties[j] - g * d as f32
                        }
                    })
                    .collect();
                let selectable: Vec<bool> = x.fused_logits.iter().map(|l| l.is_finite()).collect();
                assert_eq!(
                    x.action,
                    dart::argmax_selectable(&q, &selectable),
                    "{} g={g}",
                    a.instr_id
                );
            }
            changed += usize::from(ta.iter().zip(tb).any(|(x, y)| x.action != y.action));
            assert!(b.decisions >= 1);
        }
    }
    assert!(
        changed > 0,
        "a small distance penalty must change some decision"
    );
}

/// The STOP critic. A collecting run keeps each decision's critic input: the [STOP] and
/// current-viewpoint token states (hidden size each), STOP's probability now and its best
/// before, t / limit, and the progress cues. A
/// critic that reads only STOP's probability, `sigmoid(k·(p − c))`, at threshold 0.5 is the
/// stop threshold c, relocation included (it ranks nodes as p does): same paths. A critic that
/// reads the token states gives, at every decision, its own arithmetic on the collected input,
/// and an episode stops at the first decision whose critic probability reaches the threshold.
/// The rule without a critic is refused, naming the episode.
#[test]
fn stop_head_stops_where_the_critic_reaches_its_threshold() {
    use vln_nav::StopHead;
    let s = setup(Task::R2r, 53, 12);
    let hidden = s.model.config().hidden_size;
    let k = vln_nav::stop_head::SCALAR_FEATURES;
    let d = 2 * hidden + k;
    let plain_nav = navigator(&s, NavConfig::default());
    let collected: Vec<_> = s
        .episodes
        .iter()
        .map(|e| {
            plain_nav
                .run_collecting(e, &plain_nav.encode_text(e).unwrap())
                .unwrap()
        })
        .collect();
    for (r, tr) in &collected {
        let mut best = 0.0f32;
        for (t, x) in tr.iter().enumerate() {
            let f = x
                .stop_features
                .as_ref()
                .expect("a collecting run keeps the input");
            let m = vln_nav::stop_head::MATCH_FEATURES;
            assert_eq!(f.len(), d + m);
            // No match columns in this model: their summary is zero.
            assert_eq!(&f[d..], &vec![0.0; m][..]);
            let scalars = &f[2 * hidden..d];
            assert_eq!(
                scalars[..3],
                [x.probs[0], best, t as f32 / 15.0],
                "{}",
                r.instr_id
            );
            assert!(
                scalars[3] >= scalars[4] - 1e-6,
                "walked at least the straight line"
            );
            let ep = s
                .episodes
                .iter()
                .find(|e| e.instr_id == r.instr_id)
                .unwrap();
            let words = ep.instruction.split_whitespace().count();
            assert_eq!(scalars[6], words as f32 / 30.0);
            assert!(x.stop_head.is_none());
            best = best.max(x.probs[0]);
        }
    }
    let mut p0: Vec<f32> = collected
        .iter()
        .flat_map(|(_, tr)| tr.iter().map(|x| x.probs[0]))
        .collect();
    p0.sort_by(f32::total_cmp);
    let c = p0[p0.len() / 2];

    let ones = vec![1.0f32; d];
    let mut reads_p = vec![0.0f32; d];
    reads_p[2 * hidden] = 1.0; // STOP's probability now
    let threshold_like = StopHead {
        mean: vec![0.0; d],
        std: ones.clone(),
        w1: reads_p,
        b1: vec![0.0],
        w2: vec![10.0],
        b2: -10.0 * c,
    };
    let with = |head: &StopHead, tau: Option<f32>, cfg: NavConfig| {
        let nav = Navigator {
            stop_head: Some(head),
            cfg: NavConfig {
                stop_head: tau,
                ..cfg
            },
            ..navigator(&s, NavConfig::default())
        };
        s.episodes
            .iter()
            .map(|e| nav.run_traced(e, &nav.encode_text(e).unwrap()).unwrap())
            .collect::<Vec<_>>()
    };
    let by_threshold = traced_runs(
        &s,
        NavConfig {
            stop_threshold: Some(c),
            ..NavConfig::default()
        },
    );
    let by_head = with(&threshold_like, Some(0.5), NavConfig::default());
    // The same critic on the scalars alone (its first input is STOP's probability).
    let scalars_only = StopHead {
        mean: vec![0.0; k],
        std: vec![1.0; k],
        w1: threshold_like.w1[2 * hidden..].to_vec(),
        ..threshold_like.clone()
    };
    assert!(threshold_like.reads_tokens() && !scalars_only.reads_tokens());
    let by_scalars = with(&scalars_only, Some(0.5), NavConfig::default());
    for ((a, ta), (b, tb)) in by_head.iter().zip(&by_scalars) {
        assert_eq!(
            (&a.path, a.stop_reason),
            (&b.path, b.stop_reason),
            "{}",
            a.instr_id
        );
        let q = |t: &[vln_nav::StepTrace]| t.iter().map(|x| x.stop_head).collect::<Vec<_>>();
        assert_eq!(q(ta), q(tb));
    }
    for ((a, ta), (b, tb)) in by_threshold.iter().zip(&by_head) {
        let decided = |t: &[vln_nav::StepTrace]| -> Vec<(String, usize)> {
            t.iter().map(|x| (x.viewpoint.clone(), x.action)).collect()
        };
        assert_eq!(decided(ta), decided(tb), "{}", a.instr_id);
        // The critic's stop stays where it stands; the threshold's may relocate.
        match b.stop_reason {
            vln_nav::StopReason::Critic => {
                assert_eq!(a.stop_reason, vln_nav::StopReason::Stop);
                assert_eq!(b.path.last(), Some(&tb.last().unwrap().viewpoint));
                assert!(a.path.starts_with(&b.path), "{}", a.instr_id);
            }
            _ => assert_eq!(a.path, b.path, "{}", a.instr_id),
        }
    }
    assert!(
        by_head
            .iter()
            .any(|(r, _)| r.stop_reason == vln_nav::StopReason::Critic),
        "the critic must stop some episode"
    );

    // A critic on the token states (seeded weights).
    let mut rng = vln_rng::Rng::derive(7, 0, 0);
    let h = 8;
    let reads_states = StopHead {
        mean: vec![0.0; d],
        std: ones,
        w1: (0..h * d).map(|_| rng.uniform_f32() - 0.5).collect(),
        b1: vec![0.1; h],
        w2: (0..h).map(|_| rng.uniform_f32() - 0.5).collect(),
        b2: 0.0,
    };
    let probe = with(&reads_states, Some(1.5), NavConfig::default());
    let mut q: Vec<f32> = Vec::new();
    for ((a, ta), (b, tb)) in collected.iter().zip(&probe) {
        // A threshold above 1 never fires: the plain run.
        assert_eq!(
            (&a.path, a.decisions),
            (&b.path, b.decisions),
            "{}",
            a.instr_id
        );
        for (x, y) in ta.iter().zip(tb) {
            let f = x.stop_features.as_ref().unwrap();
            let want = reads_states.prob(reads_states.input_of(f).unwrap());
            assert_eq!(y.stop_head, Some(want));
            assert_eq!((&x.viewpoint, x.action), (&y.viewpoint, y.action));
            q.push(want);
        }
    }
    q.sort_by(f32::total_cmp);
    let tau = q[q.len() / 2];
    let mut earlier = 0;
    for ((a, _), (b, tb)) in
        collected
            .iter()
            .zip(&with(&reads_states, Some(tau), NavConfig::default()))
    {
        match tb.iter().position(|x| x.stop_head.unwrap() >= tau) {
            Some(k) => {
                assert_eq!(b.decisions, k + 1, "{}", a.instr_id);
                assert_eq!(tb[k].action, 0);
                if b.stop_reason == vln_nav::StopReason::Critic {
                    assert_eq!(b.path.last(), Some(&tb[k].viewpoint), "{}", a.instr_id);
                }
                earlier += usize::from(b.decisions < a.decisions);
            }
            None => assert_eq!(a.decisions, b.decisions),
        }
    }
    assert!(
        earlier > 0,
        "a median critic threshold must end some episode earlier"
    );

    let no_critic = navigator(
        &s,
        NavConfig {
            stop_head: Some(0.5),
            ..NavConfig::default()
        },
    );
    let e = &s.episodes[0];
    let err = no_critic
        .run(e, &no_critic.encode_text(e).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&e.instr_id) && err.contains("STOP critic"),
        "{err}"
    );
}

/// An ensemble's decisions read the mean of its models' fused scores; a model paired with
/// itself navigates as it does alone; ensembles run through `run_batch` one by one.
#[test]
fn ensemble_decides_on_the_mean_of_its_models_scores() {
    for task in [Task::R2r, Task::Reverie] {
        let s = setup(task, 131, 4);
        let other =
            gridmm::bench::seeded_model(&tiny_config(task == Task::Reverie), &Device::Cpu, 9)
                .unwrap();
        let traced = |model: &gridmm::GridMM, members: &[gridmm::GridMM]| {
            let nav = Navigator {
                model,
                members,
                ..navigator(&s, NavConfig::default())
            };
            s.episodes
                .iter()
                .map(|e| nav.run_traced(e, &nav.encode_text(e).unwrap()).unwrap())
                .collect::<Vec<_>>()
        };
        let members = [other.clone(), s.model.clone()];
        let alone = |model| traced(model, &[]);
        let ensemble = |members| traced(&s.model, members);
        let (a, b) = (alone(&s.model), alone(&other));
        // Paired with itself: the same walks and scores.
        for (x, y) in a.iter().zip(ensemble(&members[1..])) {
            assert_eq!(x.0.path, y.0.path);
            assert_eq!(x.1[0].fused_logits, y.1[0].fused_logits);
        }
        // With another model: the first decision (same observation, nothing moved yet)
        // scores the mean of the two, and some walk differs from the first model's.
        let both = ensemble(&members[..1]);
        let mut differs = false;
        for ((x, y), z) in a.iter().zip(&b).zip(&both) {
            let (fx, fy, fz) = (
                &x.1[0].fused_logits,
                &y.1[0].fused_logits,
                &z.1[0].fused_logits,
            );
            assert_eq!(fx.len(), fz.len());
            for ((p, q), r) in fx.iter().zip(fy).zip(fz) {
                if p.is_finite() {
                    assert!((0.5 * (p + q) - r).abs() < 1e-5, "{p} {q} {r}");
                } else {
                    assert!(r.is_infinite() && *r < 0.0);
                }
            }
            differs |= x.0.path != z.0.path || fx != fz;
        }
        assert!(differs, "the second model changed nothing");
        // A lockstep batch of an ensemble gives its batch-1 results.
        let nav = Navigator {
            members: &members[..1],
            ..navigator(&s, NavConfig::default())
        };
        let texts: Vec<_> = s
            .episodes
            .iter()
            .map(|e| nav.encode_text(e).unwrap())
            .collect();
        let eps: Vec<_> = s.episodes.iter().collect();
        let batch = nav
            .run_batch(&eps, &texts.iter().collect::<Vec<_>>())
            .unwrap();
        for (x, y) in batch.iter().zip(&both) {
            assert_eq!(x.path, y.0.path);
        }
        // Text encoded for another navigator is refused, naming the episode.
        let single = navigator(&s, NavConfig::default());
        let e = single
            .run(&s.episodes[0], &texts[0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&s.episodes[0].instr_id) && e.contains("ensemble"),
            "{e}"
        );
    }
}
