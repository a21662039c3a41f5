//! A compare run killed with SIGKILL part-way resumes into exactly the numbers of an
//! uninterrupted run, with no duplicated or missing episode.

use crate::common::{dart_vln, tiny_model, tmp};
use std::collections::HashSet;
use std::process::Command;
use std::time::{Duration, Instant};

fn lines(p: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(p)
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(String::from)
        .collect()
}

#[test]
fn sigkill_then_resume_equals_an_uninterrupted_run() {
    let d = tmp("resume");
    tiny_model(&d, false);
    let model = d.to_str().unwrap();
    let killed = d.join("killed");
    let args = |out: &str| -> Vec<String> {
        [
            "compare",
            "--model",
            model,
            "--variants",
            "baseline,decay+anti-loop",
            "--limit",
            "120",
            "--resamples",
            "200",
            "--quiet",
            "--out",
            out,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let mut child = Command::new(env!("CARGO_BIN_EXE_dart-vln"))
        .args(args(killed.to_str().unwrap()))
        .spawn()
        .unwrap();
    let journal = killed.join("baseline.jsonl");
    let t0 = Instant::now();
    loop {
        let n = lines(&journal).len();
        if n >= 10 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the run never wrote its journal"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run finished before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let partial = lines(&journal).len();
    assert!(partial < 120, "killed part-way ({partial} episodes done)");
    assert!(
        !killed.join("summary.json").exists(),
        "no final file before the run ends"
    );

    let a: Vec<String> = args(killed.to_str().unwrap());
    let (ok, _, err) = dart_vln(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "resume: {err}");
    let fresh = d.join("fresh");
    let b: Vec<String> = args(fresh.to_str().unwrap());
    let (ok, _, err) = dart_vln(&b.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "fresh: {err}");

    let all = lines(&journal);
    assert!(
        serde_json::from_str::<serde_json::Value>(&all[0]).unwrap()["run"].is_string(),
        "the journal starts with its run id: {}",
        all[0]
    );
    let ids: Vec<String> = all[1..]
        .iter()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["instr_id"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(
        ids.len(),
        120,
        "no missing or duplicated episode in the journal"
    );
    assert_eq!(ids.iter().collect::<HashSet<_>>().len(), 120);
    for f in ["per_episode.csv", "baseline.json", "decay+anti-loop.json"] {
        assert_eq!(
            std::fs::read(killed.join(f)).unwrap(),
            std::fs::read(fresh.join(f)).unwrap(),
            "{f} differs after resume"
        );
    }
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(killed.join("summary.json")).unwrap()).unwrap();
    assert!(s["variants"][0]["resumed_episodes"].as_u64().unwrap() >= 10);
    let leftovers: Vec<_> = std::fs::read_dir(&killed)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left behind");
}

/// A journal written under another model or variant is refused, not resumed into wrong numbers;
/// the same run resumes.
#[test]
fn a_journal_of_another_run_is_refused() {
    let d = tmp("resume-other");
    tiny_model(&d, false);
    let out = d.join("t.json");
    let eval = |variant: &str| {
        dart_vln(&[
            "eval",
            "--model",
            d.to_str().unwrap(),
            "--variant",
            variant,
            "--limit",
            "5",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let (ok, _, err) = eval("baseline");
    assert!(ok, "{err}");
    let (ok, _, err) = eval("baseline");
    assert!(ok, "same run resumes: {err}");
    let (ok, _, err) = eval("decay+anti-loop");
    assert!(!ok, "another variant must not resume this journal");
    assert!(err.contains("t.jsonl: made by another run"), "{err}");
}
