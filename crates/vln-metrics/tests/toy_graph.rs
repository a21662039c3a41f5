//! Scoring on a hand-made scan whose metric values are worked out by hand below.
//!
//! Scan "toy" (z = 0, distances in metres):
//!
//! ```text
//!   d(0,4) ---3--- c(3,4)
//!                    |
//!                    4
//!                    |
//!   a(0,0) ---3--- b(3,0) ---3--- e(6,0) ---5--- f(6,5)
//! ```
//! Edges: a-b 3, b-c 4, c-d 3, b-e 3, e-f 5. d-a is obstructed.

use std::path::PathBuf;
use vln_data::Task;
use vln_metrics::{score, Evaluation, ScoreOptions, Trajectory};
use vln_scans::ScanSet;
use vln_tasks::Episode;

fn toy_dir() -> PathBuf {
    let vps = [
        ("a", 0.0, 0.0),
        ("b", 3.0, 0.0),
        ("c", 3.0, 4.0),
        ("d", 0.0, 4.0),
        ("e", 6.0, 0.0),
        ("f", 6.0, 5.0),
    ];
    let edges = [(0, 1), (1, 2), (2, 3), (1, 4), (4, 5)];
    let n = vps.len();
    let items: Vec<_> = vps
        .iter()
        .enumerate()
        .map(|(i, (id, x, y))| {
            let unob: Vec<bool> = (0..n).map(|j| edges.iter().any(|&(p, q)| (p, q) == (i, j) || (q, p) == (i, j))).collect();
            serde_json::json!({"image_id": id, "included": true, "unobstructed": unob, "visible": vec![true; n],
                "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, 0.0, 0, 0, 0, 1], "height": 1.5})
        })
        .collect();
    // One folder per call: tests run in parallel and must not read a file another is writing.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let dir = std::env::temp_dir().join(format!("vln-metrics-toy-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("toy_connectivity.json"),
        serde_json::to_string(&items).unwrap(),
    )
    .unwrap();
    dir
}

fn ep(id: &str, path: &[&str], obj: Option<&str>, goals: &[&str]) -> Episode {
    Episode {
        instr_id: id.into(),
        scan: "toy".into(),
        path_id: "1".into(),
        path: path.iter().map(|s| s.to_string()).collect(),
        heading: 0.0,
        instruction: "walk".into(),
        obj_id: obj.map(String::from),
        goals: goals.iter().map(|s| s.to_string()).collect(),
    }
}

fn traj(id: &str, path: &[&str], obj: Option<&str>) -> Trajectory {
    Trajectory {
        instr_id: id.into(),
        path: path.iter().map(|s| s.to_string()).collect(),
        pred_obj_id: obj.map(String::from),
    }
}

fn run(
    task: Task,
    eps: &[Episode],
    trajs: &[Trajectory],
    opts: &ScoreOptions,
) -> Result<Evaluation, String> {
    let scans = ScanSet::new(toy_dir());
    score(task, eps, trajs, &scans, "sub.json", opts).map_err(|e| e.to_string())
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

#[test]
fn r2r_metrics_by_hand() {
    // Reference a→b→c (7 m). Episode 0 goes a→b→e→b→c (TL 3+3+3+4 = 13), ends at the goal.
    // Episode 1 goes a→b→e→f (TL 11): NE = d(f,c) = 5+3+4 = 12, fails; it passed b, 4 m from c,
    // so no oracle success either (min distance 4 ≥ 3).
    let eps = [
        ep("1_0", &["a", "b", "c"], None, &["c"]),
        ep("1_1", &["a", "b", "c"], None, &["c"]),
    ];
    let trajs = [
        traj("1_0", &["a", "b", "e", "b", "c"], None),
        traj("1_1", &["a", "b", "e", "f"], None),
    ];
    let ev = run(Task::R2r, &eps, &trajs, &ScoreOptions::default()).unwrap();
    let (s0, s1) = (&ev.per_episode[0], &ev.per_episode[1]);
    assert!(close(s0.trajectory_length, 13.0) && close(s0.nav_error, 0.0));
    assert_eq!((s0.success, s0.oracle_success), (1.0, 1.0));
    assert!(close(s0.spl, 7.0 / 13.0));
    assert_eq!((s0.steps, s0.backtracks), (4, 1), "b→e→b is one backtrack");
    // nDTW episode 0: P = a b e b c, R = a b c. Warping a-a 0, b-b 0, e-b 3, b-b 0, c-c 0: DTW 3.
    assert!(close(s0.ndtw, (-3.0f64 / 9.0).exp()));
    assert!(close(s0.sdtw, s0.ndtw));
    // CLS episode 0: every reference node is on the path, PC = 1; expected = 7, L(P) = 13,
    // LS = 7 / (7 + 6).
    assert!(close(s0.cls, 7.0 / 13.0));
    assert!(close(s1.trajectory_length, 11.0) && close(s1.nav_error, 12.0));
    assert_eq!((s1.success, s1.oracle_success, s1.spl), (0.0, 0.0, 0.0));
    // CLS episode 1: min distances a 0, b 0, c 4 → PC = (2 + e^{-4/3}) / 3.
    let pc = (2.0 + (-4.0f64 / 3.0).exp()) / 3.0;
    let e = pc * 7.0;
    assert!(close(s1.cls, pc * e / (e + (e - 11.0).abs())));
    // nDTW episode 1: P = a b e f, R = a b c; best: a-a 0, b-b 0, e-c d(e,c)=7? or e-b 3 then f-c 12:
    // paths: (a,a)(b,b)(e,b)(f,c) = 0+0+3+12 = 15; (a,a)(b,b)(e,c)(f,c) = 0+0+7+12 = 19. DTW = 15.
    assert!(close(s1.ndtw, (-15.0f64 / 9.0).exp()));
    let sm = &ev.summary;
    assert!(close(sm.sr, 50.0) && close(sm.osr, 50.0) && close(sm.tl, 12.0) && close(sm.ne, 6.0));
    assert!(close(sm.spl, 50.0 * 7.0 / 13.0));
    // 1 backtrack over 4 + 3 moves.
    assert!(close(sm.backtrack_rate, 100.0 / 7.0));
    assert!(close(sm.steps, 3.5));
    let keys: Vec<String> = sm.to_json().as_object().unwrap().keys().cloned().collect();
    assert_eq!(
        keys,
        [
            "episodes",
            "TL",
            "NE",
            "SR",
            "OSR",
            "SPL",
            "nDTW",
            "SDTW",
            "CLS",
            "backtrack_rate",
            "steps"
        ]
    );
}

#[test]
fn oracle_success_within_radius() {
    // Goal d; the agent passes c (3 m from d, not < 3) then stops at b: no oracle success.
    // A second agent stops at e but passed d itself: oracle success, NE = d(e,d) = 10.
    let eps = [
        ep("2_0", &["a", "b", "c", "d"], None, &["d"]),
        ep("2_1", &["a", "b", "c", "d"], None, &["d"]),
    ];
    let trajs = [
        traj("2_0", &["a", "b", "c", "b"], None),
        traj("2_1", &["a", "b", "c", "d", "c", "b", "e"], None),
    ];
    let ev = run(Task::R2r, &eps, &trajs, &ScoreOptions::default()).unwrap();
    assert_eq!(ev.per_episode[0].oracle_success, 0.0);
    assert_eq!(ev.per_episode[1].oracle_success, 1.0);
    assert!(close(ev.per_episode[1].nav_error, 10.0));
}

#[test]
fn reverie_goals_and_grounding() {
    // Object 9 is visible from c and d. Reference a→b→c (7 m).
    // Episode 0 stops at d (TL 10) with the right object: SR 1, SPL 0.7, RGS 1, RGSPL 0.7.
    // Episode 1 stops at b with the wrong object, having passed nowhere near: SR 0, OSR 0.
    let eps = [
        ep("3_9_0", &["a", "b", "c"], Some("9"), &["c", "d"]),
        ep("3_9_1", &["a", "b", "c"], Some("9"), &["c", "d"]),
    ];
    let trajs = [
        traj("3_9_0", &["a", "b", "c", "d"], Some("9")),
        traj("3_9_1", &["a", "b"], Some("4")),
    ];
    let ev = run(Task::Reverie, &eps, &trajs, &ScoreOptions::default()).unwrap();
    let s0 = &ev.per_episode[0];
    assert_eq!(
        (s0.success, s0.oracle_success, s0.rgs),
        (1.0, 1.0, Some(1.0))
    );
    assert!(close(s0.spl, 0.7) && close(s0.rgspl.unwrap(), 0.7));
    let s1 = &ev.per_episode[1];
    assert_eq!(
        (s1.success, s1.oracle_success, s1.rgs, s1.rgspl),
        (0.0, 0.0, Some(0.0), Some(0.0))
    );
    assert!(close(ev.summary.rgs, 50.0) && close(ev.summary.rgspl, 35.0));
    let keys: Vec<String> = ev
        .summary
        .to_json()
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert_eq!(
        keys,
        [
            "episodes",
            "TL",
            "NE",
            "SR",
            "OSR",
            "SPL",
            "RGS",
            "RGSPL",
            "backtrack_rate",
            "steps"
        ]
    );
}

#[test]
fn bad_submissions_are_named() {
    let eps = [
        ep("1_0", &["a", "b", "c"], None, &["c"]),
        ep("1_1", &["a", "b", "c"], None, &["c"]),
    ];
    let err =
        |trajs: &[Trajectory], opts: &ScoreOptions| run(Task::R2r, &eps, trajs, opts).unwrap_err();
    let strict = ScoreOptions::default();
    let both = |a: Trajectory| [a, traj("1_1", &["a"], None)];
    let e = err(&both(traj("9_9", &["a"], None)), &strict);
    assert!(
        e.contains("sub.json") && e.contains("unknown instr_id 9_9"),
        "{e}"
    );
    let e = err(
        &[traj("1_0", &["a"], None), traj("1_0", &["a"], None)],
        &strict,
    );
    assert!(e.contains("duplicate instr_id 1_0"), "{e}");
    let e = err(&both(traj("1_0", &["b", "c"], None)), &strict);
    assert!(
        e.contains("instr_id 1_0") && e.contains("starts at b") && e.contains("starts at a"),
        "{e}"
    );
    let e = err(&both(traj("1_0", &["a", "b", "c", "a"], None)), &strict);
    assert!(
        e.contains("hop 2 from c to a") && e.contains("not a navigable edge"),
        "{e}"
    );
    let e = err(&both(traj("1_0", &["a", "zz"], None)), &strict);
    assert!(
        e.contains("unknown viewpoint zz") && e.contains("toy"),
        "{e}"
    );
    let e = err(&[traj("1_0", &["a"], None)], &strict);
    assert!(
        e.contains("1 of 2 episodes") && e.contains("1_1") && e.contains("--allow-partial"),
        "{e}"
    );
    let ok = run(
        Task::R2r,
        &eps,
        &[traj("1_0", &["a", "b", "c"], None)],
        &ScoreOptions {
            allow_partial: true,
        },
    )
    .unwrap();
    assert_eq!(ok.summary.episodes, 1);
    assert!(close(ok.summary.sr, 100.0));
    // Unknown scan: the episode's building has no connectivity file.
    let mut other = eps[0].clone();
    other.scan = "NOSCAN".into();
    let e = run(Task::R2r, &[other], &[traj("1_0", &["a"], None)], &strict).unwrap_err();
    assert!(e.contains("unknown scan \"NOSCAN\""), "{e}");
}
