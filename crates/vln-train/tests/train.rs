//! Expert, loss decrease, determinism and checkpoint round-trip on real scans with synthetic
//! observations and fixed fake text features (no feature cache or text encoder needed).

use candle_core::{Device, Tensor};
use gridmm::GridMMConfig;
use std::sync::Arc;
use vln_data::{DataDir, Task};
use vln_nav::ModelPackage;
use vln_nav::NavConfig;
use vln_observe::synthetic::SyntheticObservations;
use vln_rng::Rng;
use vln_scans::ScanSet;
use vln_tasks::Episode;
use vln_text::{TextError, TextFeatures};
use vln_train::{expert, zero_id_tokenizer, Hyper, TrainCtx, TrainState, Trainer};

const TF: usize = 16;

/// Deterministic pseudo-features of the instruction's words (hash → values).
struct FakeText;
impl TextFeatures for FakeText {
    fn features(&self, text: &str, max_len: usize) -> Result<Tensor, TextError> {
        let words: Vec<&str> = text
            .split_whitespace()
            .take(max_len.saturating_sub(2))
            .collect();
        let mut v = Vec::new();
        for w in std::iter::once("[CLS]")
            .chain(words.iter().copied())
            .chain(std::iter::once("[SEP]"))
        {
            let h = w.bytes().fold(1469598103934665603u64, |h, b| {
                (h ^ b as u64).wrapping_mul(1099511628211)
            });
            let mut r = Rng::new(h);
            v.extend((0..TF).map(|_| r.normal() as f32));
        }
        let l = v.len() / TF;
        Tensor::from_vec(v, (1, l, TF), &Device::Cpu).map_err(|e| TextError::Encode(e.to_string()))
    }
}

fn tiny() -> GridMMConfig {
    GridMMConfig {
        vocab_size: 1,
        text_feature_size: TF,
        max_action_steps: 20,
        ..GridMMConfig::tiny()
    }
}

fn data() -> (DataDir, Arc<ScanSet>, Vec<Episode>) {
    let d = DataDir::locate(None).expect("data folder");
    let scans = Arc::new(ScanSet::new(d.connectivity_dir()));
    let eps = vln_tasks::load_split(&d, Task::R2r, "val_seen").expect("split");
    (d, scans, eps)
}

#[test]
fn expert_stops_at_goal_and_follows_shortest_paths() {
    let (_, scans, eps) = data();
    let mut checked = 0;
    for ep in eps.iter().take(30) {
        let scan = scans.get(&ep.scan).unwrap();
        let goals = expert::goal_indices(&scan, ep);
        let goal = goals[0];
        assert_eq!(
            expert::expert_action(&scan, goal, &[], &[], &goals),
            Some(0)
        );
        // At the start, with its neighbours as the (unvisited) graph nodes.
        let start = scan.index_of(ep.start()).unwrap();
        if start == goal {
            continue;
        }
        let nodes: Vec<usize> = std::iter::once(start)
            .chain(scan.neighbours(start))
            .collect();
        let a = expert::expert_action(&scan, start, &nodes, &[start], &goals).expect("a node");
        assert!(a > 1, "never STOP or the visited start");
        let v = nodes[a - 1];
        let d = scan.distance(start, v) + scan.distance(v, goal);
        assert!(
            (d - scan.distance(start, goal)).abs() < 1e-6,
            "{} lies on a shortest path",
            ep.instr_id
        );
        checked += 1;
    }
    assert!(checked > 10);
}

struct Env {
    scans: Arc<ScanSet>,
    obs: SyntheticObservations,
    tok: vln_tasks::tokenize::InstructionTokenizer,
    eps: Vec<Episode>,
}

fn env() -> Env {
    let (_, scans, eps) = data();
    let cfg = tiny();
    let obs = SyntheticObservations {
        scans: scans.clone(),
        view_dim: cfg.image_feat_size,
        grid_dim: cfg.grid_feat_size,
        obj_dim: None,
        seed: 1,
    };
    Env {
        scans,
        obs,
        tok: zero_id_tokenizer().unwrap(),
        eps: eps.into_iter().take(4).collect(),
    }
}

fn ctx<'a>(e: &'a Env, text: &'a FakeText, teacher_ratio: f64) -> TrainCtx<'a> {
    TrainCtx {
        scans: &e.scans,
        observations: &e.obs,
        tokenizer: &e.tok,
        text,
        nav: NavConfig {
            max_action_len: 8,
            max_instr_len: 40,
            dart: Default::default(),
            stop_pos: Default::default(),
            view_text_match: Vec::new(),
            view_room_match: Vec::new(),
            view_text_profile: false,
            stop_threshold: None,
            stop_patience: None,
            distance_penalty: None,
            stop_head: None,
        },
        hyper: Hyper {
            task_is_reverie: false,
            teacher_ratio,
            grounding_weight: 1.0,
            stop_weight: 1.0,
            goal_weight: 0.0,
            near_goal_stop: 0.0,
            path_cost_weight: 0.0,
            scst_weight: 0.0,
            clip_norm: 10.0,
            feature_dropout: 0.0,
            dropout: 0.0,
            seed: 5,
        },
    }
}

/// The environment's episodes as one batch, keyed by position.
fn batch(e: &Env) -> Vec<(u64, &Episode)> {
    e.eps
        .iter()
        .enumerate()
        .map(|(i, ep)| (i as u64, ep))
        .collect()
}

fn losses(e: &Env, steps: usize, teacher_ratio: f64) -> (Trainer, Vec<f64>) {
    let text = FakeText;
    let c = ctx(e, &text, teacher_ratio);
    let mut t = Trainer::new(&tiny(), 11, 3e-3, 0.0).unwrap();
    let batch = batch(e);
    let mut out = Vec::new();
    for _ in 0..steps {
        let s = t.batch_step(&c, &batch).unwrap();
        out.push(s.nav_loss_sum / s.steps.max(1) as f64);
    }
    (t, out)
}

#[test]
fn training_steps_decrease_the_loss() {
    let e = env();
    let (_, l) = losses(&e, 12, 1.0);
    assert!(l.iter().all(|x| x.is_finite()), "{l:?}");
    assert!(
        l[l.len() - 1] < 0.7 * l[0],
        "loss should fall on a handful of episodes: {l:?}"
    );
}

#[test]
fn same_seed_same_losses() {
    let e = env();
    let (_, a) = losses(&e, 3, 0.5);
    let (_, b) = losses(&e, 3, 0.5);
    assert_eq!(a, b);
}

/// Saves `t` (after 2 steps of the 4-episode batch) as a checkpoint of epoch 2 into `dir`.
fn save_after_two_steps(t: &Trainer, dir: &std::path::Path) {
    let meta = ModelPackage {
        model: tiny(),
        max_action_len: 8,
        max_instr_len: 40,
        features: Some("synthetic:1".into()),
        stop_pos: Default::default(),
        view_text_match: Vec::new(),
        view_room_match: Vec::new(),
        view_text_profile: false,
        stop_threshold: None,
        stop_patience: None,
        distance_penalty: None,
        stop_head: None,
        ensemble: Vec::new(),
    };
    let st = TrainState {
        epoch: 2,
        seed: 11,
        optimizer_steps: t.opt.step_t,
        stream_pos: 8,
        train_secs: 0.0,
        options: serde_json::Value::Null,
    };
    t.save(dir, &meta, &st).unwrap();
}

/// The checkpoint in `dir` holds a model package that loads (strictly: GridMM's keys only).
fn assert_loadable_package(dir: &std::path::Path) {
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let mc = GridMMConfig::from_json_value(&cfg["model"]).unwrap();
    gridmm::GridMM::load(&mc, &dir.join("model.safetensors"), &Device::Cpu).unwrap();
}

#[test]
fn checkpoint_resume_round_trip() {
    let e = env();
    let text = FakeText;
    let c = ctx(&e, &text, 0.5);
    let batch = batch(&e);
    // Reference: 3 uninterrupted steps.
    let (_, reference) = losses(&e, 3, 0.5);
    // 2 steps, checkpoint, fresh trainer with another seed, load, 1 more step.
    let (t, _) = losses(&e, 2, 0.5);
    let dir = std::env::temp_dir().join(format!("vln-train-ckpt-{}", std::process::id()));
    save_after_two_steps(&t, &dir);
    let mut r = Trainer::new(&tiny(), 99, 3e-3, 0.0).unwrap();
    let back = r.load(&dir).unwrap();
    assert_eq!(
        (back.epoch, back.optimizer_steps, back.stream_pos),
        (2, 2, 8)
    );
    let s = r.batch_step(&c, &batch).unwrap();
    let third = s.nav_loss_sum / s.steps.max(1) as f64;
    assert!(
        (third - reference[2]).abs() < 1e-5,
        "resumed {third} vs uninterrupted {}",
        reference[2]
    );
    assert_loadable_package(&dir);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_is_one_unit_even_when_a_save_is_cut_off() {
    let e = env();
    let base = std::env::temp_dir().join(format!("vln-train-unit-{}", std::process::id()));
    let (a, b) = (base.join("a"), base.join("b"));
    // `a`: the checkpoint after 2 steps; `b`: the same run saved after a third step.
    save_after_two_steps(&losses(&e, 2, 0.5).0, &a);
    save_after_two_steps(&losses(&e, 3, 0.5).0, &b);
    let read = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).unwrap();
    let steps = |d: &std::path::Path| {
        let mut r = Trainer::new(&tiny(), 99, 3e-3, 0.0).unwrap();
        r.load(d).map(|s| s.optimizer_steps)
    };

    // Cut off before its commit point: the staged weights are dropped, `a` resumes as saved.
    std::fs::write(
        a.join("model.safetensors.next"),
        read(&b, "model.safetensors"),
    )
    .unwrap();
    assert_eq!(steps(&a).unwrap(), 2);
    assert!(!a.join("model.safetensors.next").exists());

    // Cut off after it (state and optimizer of `b` in place, its weights still staged): the
    // load completes the save and resumes `b`.
    let c_dir = base.join("c");
    std::fs::create_dir_all(&c_dir).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(a.join(f), c_dir.join(f)).unwrap();
    }
    std::fs::copy(
        b.join("model.safetensors"),
        c_dir.join("model.safetensors.next"),
    )
    .unwrap();
    for f in ["optimizer.safetensors", "train_state.json"] {
        std::fs::copy(b.join(f), c_dir.join(f)).unwrap();
    }
    assert_eq!(steps(&c_dir).unwrap(), 3);
    assert_eq!(
        read(&c_dir, "model.safetensors"),
        read(&b, "model.safetensors")
    );

    // Later weights beside an earlier state and moments (no staged file): refused, naming the
    // file and the epoch of the state.
    std::fs::copy(b.join("model.safetensors"), a.join("model.safetensors")).unwrap();
    let err = steps(&a).unwrap_err().to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("epoch 2"),
        "{err}"
    );
    // A state from before the digests were recorded loads as it did (unchecked: the state's
    // own step count, the later weights).
    let mut legacy: serde_json::Value =
        serde_json::from_slice(&read(&a, "train_state.json")).unwrap();
    legacy.as_object_mut().unwrap().remove("files").unwrap();
    std::fs::write(a.join("train_state.json"), legacy.to_string()).unwrap();
    assert_eq!(steps(&a).unwrap(), 2);
    let _ = std::fs::remove_dir_all(&base);
}

/// (Summed navigation CE, supervised steps) of one teacher-forced batch step of a fresh model,
/// with `set` applied to the hyper-parameters. Teacher forcing keeps the decisions (and the one
/// STOP step per episode) independent of the hyper-parameters.
fn first_step_loss(e: &Env, set: impl Fn(&mut Hyper)) -> (f64, usize) {
    let text = FakeText;
    let mut c = ctx(e, &text, 1.0);
    set(&mut c.hyper);
    let mut t = Trainer::new(&tiny(), 11, 3e-3, 0.0).unwrap();
    let s = t.batch_step(&c, &batch(e)).unwrap();
    (s.nav_loss_sum, s.steps)
}

#[test]
fn stop_weight_scales_only_the_stop_step_loss() {
    let e = env();
    let loss = |w: f64| first_step_loss(&e, |h| h.stop_weight = w);
    let (l1, n1) = loss(1.0);
    let (l2, n2) = loss(2.0);
    let (l3, n3) = loss(3.0);
    assert_eq!((n1, n2), (n2, n3), "same supervised steps");
    let stop_ce = l2 - l1;
    assert!(
        stop_ce > 1e-3,
        "the STOP steps' CE must grow with the weight: {l1} {l2}"
    );
    assert!(
        ((l3 - l1) - 2.0 * stop_ce).abs() < 1e-3 * l3.abs().max(1.0),
        "linear in the weight: {l1} {l2} {l3}"
    );
    assert!(stop_ce < l1, "the move steps stay unweighted");
}

#[test]
fn near_goal_stop_moves_target_mass_to_stop_only_where_stopping_succeeds() {
    let e = env();
    let text = FakeText;
    let b = batch(&e);
    // Six teacher-forced steps: five plain ones (so STOP's score has moved away from the
    // others'), then one whose loss is read at share m. Teacher-forced: the same walk at
    // every share, so only the targets differ.
    let loss = |m: f64| {
        let plain = ctx(&e, &text, 1.0);
        let mut t = Trainer::new(&tiny(), 11, 3e-3, 0.0).unwrap();
        for _ in 0..5 {
            t.batch_step(&plain, &b).unwrap();
        }
        let mut c = ctx(&e, &text, 1.0);
        c.hyper.near_goal_stop = m;
        let s = t.batch_step(&c, &b).unwrap();
        (s.nav_loss_sum, s.steps)
    };
    let (l0, n0) = loss(0.0);
    let (lh, nh) = loss(0.5);
    let (l1, n1) = loss(1.0);
    assert_eq!((n0, nh), (nh, n1), "same supervised steps");
    assert!(
        (l1 - l0).abs() > 1e-2,
        "the real paths pass within 3 m of their goals before reaching them: {l0} {l1}"
    );
    // Each affected step's loss is (1 − m)·CE(expert) + m·CE(STOP): linear in m.
    assert!(
        (lh - 0.5 * (l0 + l1)).abs() < 1e-4 * l1.abs().max(1.0),
        "linear in the share: {l0} {lh} {l1}"
    );
}

/// A teacher-forced step (same decisions, so only the dropped values differ) with a dropout
/// rate `p` set by `set`: it repeats exactly and differs from rate 0, which is also repeated.
fn assert_dropout_changes_the_step_reproducibly(e: &Env, p: f64, set: fn(&mut Hyper, f64)) {
    let loss = |p: f64| first_step_loss(e, |h| set(h, p));
    let (l0, n0) = loss(0.0);
    let (la, na) = loss(p);
    let (lb, _) = loss(p);
    assert_eq!(n0, na, "teacher forcing: the same supervised steps");
    assert_eq!(la, lb, "the masks are functions of (seed, episode)");
    assert!(
        (la - l0).abs() > 1e-4,
        "dropout must change the loss: {l0} vs {la}"
    );
    // No mask outlives its step: a later step at rate 0 is the first's.
    assert_eq!(loss(0.0), (l0, n0));
}

#[test]
fn feature_dropout_changes_the_step_reproducibly() {
    assert_dropout_changes_the_step_reproducibly(&env(), 0.4, |h, p| h.feature_dropout = p);
}

#[test]
fn hidden_dropout_changes_the_step_reproducibly() {
    assert_dropout_changes_the_step_reproducibly(&env(), 0.1, |h, p| h.dropout = p);
}

/// Trainer with the goal head, `steps` teacher-forced batch steps at goal weight `w`: the
/// per-step (navigation CE sum, goal BCE sum, goal steps, supervised steps).
fn goal_steps(e: &Env, w: f64, steps: usize) -> (Trainer, Vec<(f64, f64, usize, usize)>) {
    let text = FakeText;
    let mut c = ctx(e, &text, 1.0);
    c.hyper.goal_weight = w;
    let mut t = Trainer::new(&tiny(), 11, 3e-3, 0.0).unwrap();
    t.add_goal_head().unwrap();
    let b = batch(e);
    let out = (0..steps)
        .map(|_| {
            let s = t.batch_step(&c, &b).unwrap();
            (s.nav_loss_sum, s.goal_loss_sum, s.goal_steps, s.steps)
        })
        .collect();
    (t, out)
}

#[test]
fn the_goal_auxiliary_adds_a_weighted_bce_at_every_step_and_learns() {
    let e = env();
    // A zero-initialised head: BCE ln 2 at every supervised step, scaled by the weight, and
    // the navigation CE of the first step untouched (the head adds no gradient before it).
    let (_, one) = goal_steps(&e, 1.0, 1);
    let (_, two) = goal_steps(&e, 2.0, 1);
    let (nav, goal, n_goal, n) = one[0];
    assert_eq!(n_goal, n, "one goal term per supervised step");
    assert!(
        (goal / n as f64 - std::f64::consts::LN_2).abs() < 1e-5,
        "{goal}"
    );
    assert!((two[0].1 - 2.0 * goal).abs() < 1e-4, "linear in the weight");
    assert_eq!(nav, first_step_loss(&e, |_| {}).0, "same navigation CE");
    // Off (weight 0) the head is not used at all.
    let (_, off) = goal_steps(&e, 0.0, 1);
    assert_eq!((off[0].1, off[0].2), (0.0, 0));
    // It learns: the mean BCE falls over a few steps on these episodes.
    let (_, run) = goal_steps(&e, 1.0, 12);
    let mean = |x: &(f64, f64, usize, usize)| x.1 / x.2 as f64;
    assert!(
        mean(&run[11]) < 0.8 * mean(&run[0]),
        "{:?}",
        run.iter().map(mean).collect::<Vec<_>>()
    );
}

#[test]
fn the_goal_head_is_checkpointed_beside_the_model_and_resumed() {
    let e = env();
    let text = FakeText;
    let mut c = ctx(&e, &text, 1.0);
    c.hyper.goal_weight = 1.0;
    let b = batch(&e);
    let (_, reference) = goal_steps(&e, 1.0, 3);
    let (t, _) = goal_steps(&e, 1.0, 2);
    let dir = std::env::temp_dir().join(format!("vln-train-goal-{}", std::process::id()));
    save_after_two_steps(&t, &dir);
    assert!(dir.join("goal-head.safetensors").is_file());
    let mut r = Trainer::new(&tiny(), 99, 3e-3, 0.0).unwrap();
    r.add_goal_head().unwrap();
    r.load(&dir).unwrap();
    let s = r.batch_step(&c, &b).unwrap();
    assert!(
        (s.goal_loss_sum - reference[2].1).abs() < 1e-5,
        "resumed {} vs uninterrupted {}",
        s.goal_loss_sum,
        reference[2].1
    );
    // The package keeps GridMM's keys only: the model loads, strictly, without the head.
    assert_loadable_package(&dir);
    // A run that trained the head cannot resume without its file.
    std::fs::remove_file(dir.join("goal-head.safetensors")).unwrap();
    let mut r = Trainer::new(&tiny(), 99, 3e-3, 0.0).unwrap();
    r.add_goal_head().unwrap();
    let err = r.load(&dir).unwrap_err().to_string();
    assert!(err.contains("goal-head.safetensors"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two batch steps at teacher ratio `tr` with `set` applied to the hyper-parameters.
fn two_steps(e: &Env, tr: f64, set: impl Fn(&mut Hyper)) -> Vec<vln_train::BatchStats> {
    let text = FakeText;
    let mut c = ctx(e, &text, tr);
    set(&mut c.hyper);
    let mut t = Trainer::new(&tiny(), 11, 3e-3, 0.0).unwrap();
    let b = batch(e);
    (0..2).map(|_| t.batch_step(&c, &b).unwrap()).collect()
}

/// [`two_steps`] at path-cost weight `w`: each step's (navigation CE sum, path-cost episodes,
/// path-cost sum).
fn path_cost_steps(e: &Env, w: f64, tr: f64) -> Vec<(f64, usize, f64)> {
    two_steps(e, tr, |h| h.path_cost_weight = w)
        .iter()
        .map(|s| (s.nav_loss_sum, s.path_cost_episodes, s.path_cost_sum))
        .collect()
}

#[test]
fn the_path_cost_term_charges_sampled_walks_only() {
    let e = env();
    let off = path_cost_steps(&e, 0.0, 0.0);
    let on = path_cost_steps(&e, 1.0, 0.0);
    assert_eq!(off[0].1, 0, "off: no episode is charged");
    assert_eq!(on[0].1, e.eps.len(), "every sampled episode is charged");
    assert!(
        on[0].2 > 0.0,
        "an untrained navigator's walks cost something"
    );
    assert_eq!(on[0].0, off[0].0, "the term adds no imitation loss");
    assert_ne!(on[1].0, off[1].0, "its gradient moves the weights");
    assert_eq!(path_cost_steps(&e, 1.0, 0.0), on, "reproducible");
    // Teacher-forced episodes walk the expert's path: nothing is charged, nothing changes.
    let forced = path_cost_steps(&e, 1.0, 1.0);
    assert_eq!(forced, path_cost_steps(&e, 0.0, 1.0));
    assert_eq!(forced[0].1, 0);
}

/// [`two_steps`] at self-critical weight `w`: each step's (navigation CE sum, charged
/// episodes, sampled SPL sum, greedy SPL sum).
fn scst_steps(e: &Env, w: f64, tr: f64) -> Vec<(f64, usize, f64, f64)> {
    two_steps(e, tr, |h| h.scst_weight = w)
        .iter()
        .map(|s| {
            let n = s.scst_episodes;
            (s.nav_loss_sum, n, s.scst_sampled_spl, s.scst_greedy_spl)
        })
        .collect()
}

#[test]
fn the_self_critical_term_reads_sampled_and_greedy_walks_only_when_sampling() {
    let e = env();
    let off = scst_steps(&e, 0.0, 0.0);
    let on = scst_steps(&e, 1.0, 0.0);
    assert_eq!(off[0].1, 0, "off: no greedy walks");
    assert_eq!(on[0].1, e.eps.len(), "one greedy walk per sampled episode");
    for &(_, n, s, g) in &on {
        assert!((0.0..=n as f64).contains(&s) && (0.0..=n as f64).contains(&g));
    }
    assert_eq!(on[0].0, off[0].0, "the term adds no imitation loss");
    assert_eq!(scst_steps(&e, 1.0, 0.0), on, "reproducible");
    // (An untrained navigator's walks all fail, so the advantage, and the term, is 0 here;
    // its sign and size are the unit tests' in `self_critic`.)
    let forced = scst_steps(&e, 1.0, 1.0);
    assert_eq!(forced, scst_steps(&e, 0.0, 1.0));
    assert_eq!(forced[0].1, 0);
}
