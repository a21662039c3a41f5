//! `dart-vln data fetch`: from an HTTP mirror on loopback (resuming a partial download with a
//! `Range` request, skipping files already present), from a local folder, and refusing a mirror
//! file whose checksum is wrong (named, nothing left under its real name).

use crate::common::{dart_vln, tmp};
use sha2::{Digest, Sha256};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

fn shared_data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data")
}

/// `dart-vln data fetch --dest DEST FROM --manifest MANIFEST -q`, FROM being `--mirror DIR|URL`
/// or `--sources FILE`.
fn fetch(dest: &Path, from: [&str; 2], manifest: &Path) -> (bool, String, String) {
    dart_vln(&[
        "data",
        "fetch",
        "--dest",
        dest.to_str().unwrap(),
        from[0],
        from[1],
        "--manifest",
        manifest.to_str().unwrap(),
        "-q",
    ])
}

fn sha(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A one-request-per-connection HTTP/1.1 file server over `root` (GET with optional
/// `Range: bytes=N-`), recording each request line and its Range header.
fn serve(root: PathBuf) -> (String, Arc<Mutex<Vec<String>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let base = format!("http://{}/", listener.local_addr().unwrap());
    let log = Arc::new(Mutex::new(Vec::new()));
    let log2 = log.clone();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { continue };
            let mut reader = BufReader::new(conn.try_clone().unwrap());
            let mut first = String::new();
            if reader.read_line(&mut first).is_err() {
                continue;
            }
            let mut range: Option<u64> = None;
            loop {
                let mut h = String::new();
                if reader.read_line(&mut h).is_err() || h.trim().is_empty() {
                    break;
                }
                if let Some(v) = h.to_ascii_lowercase().strip_prefix("range: bytes=") {
                    range = v.trim().trim_end_matches('-').parse().ok();
                }
            }
            let path = first
                .split_whitespace()
                .nth(1)
                .unwrap_or("/")
                .trim_start_matches('/')
                .to_string();
            log2.lock().unwrap().push(format!("{path} range={range:?}"));
            let resp = match std::fs::read(root.join(&path)) {
                Err(_) => b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n".to_vec(),
                Ok(body) => match range {
                    Some(r) if (r as usize) < body.len() => {
                        let part = &body[r as usize..];
                        let mut v = format!("HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {r}-{}/{}\r\nConnection: close\r\n\r\n", part.len(), body.len() - 1, body.len()).into_bytes();
                        v.extend_from_slice(part);
                        v
                    }
                    Some(_) => format!("HTTP/1.1 416 Range Not Satisfiable\r\nContent-Range: bytes */{}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n", body.len()).into_bytes(),
                    None => {
                        let mut v = format!("HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len()).into_bytes();
                        v.extend_from_slice(&body);
                        v
                    }
                },
            };
            let _ = conn.write_all(&resp);
        }
    });
    (base, log)
}

fn manifest(dir: &Path, files: &[&str]) -> PathBuf {
    let text: String = files
        .iter()
        .map(|f| {
            format!(
                "{}  ./{f}\n",
                sha(&std::fs::read(shared_data().join(f)).unwrap())
            )
        })
        .collect();
    let p = dir.join("SUBSET.sha256");
    std::fs::write(&p, text).unwrap();
    p
}

const FILES: [&str; 3] = [
    "R2R/R2R_val_seen.json",
    "connectivity/scans.txt",
    "connectivity/8194nk5LbLH_connectivity.json",
];

#[test]
fn fetch_from_http_mirror_resumes_partial_and_skips_present() {
    let dir = tmp("fetch-http");
    let m = manifest(&dir, &FILES);
    let (base, log) = serve(shared_data());
    let dest = dir.join("data");
    // A partial download of the first file and a complete copy of the second.
    std::fs::create_dir_all(dest.join("R2R")).unwrap();
    std::fs::create_dir_all(dest.join("connectivity")).unwrap();
    let full = std::fs::read(shared_data().join(FILES[0])).unwrap();
    std::fs::write(dest.join("R2R/R2R_val_seen.json.part"), &full[..1000]).unwrap();
    std::fs::copy(shared_data().join(FILES[1]), dest.join(FILES[1])).unwrap();

    let (ok, out, err) = fetch(&dest, ["--mirror", &base], &m);
    assert!(ok, "{err}");
    assert!(
        out.contains("2 fetched (1 resumed), 1 already present"),
        "{out}"
    );
    let seen = log.lock().unwrap().clone();
    assert!(
        seen.contains(&"R2R/R2R_val_seen.json range=Some(1000)".to_string()),
        "{seen:?}"
    );
    assert!(
        !seen.iter().any(|s| s.starts_with("connectivity/scans.txt")),
        "present file re-downloaded: {seen:?}"
    );
    for f in FILES {
        assert_eq!(
            std::fs::read(dest.join(f)).unwrap(),
            std::fs::read(shared_data().join(f)).unwrap(),
            "{f}"
        );
    }
    assert!(!dest.join("R2R/R2R_val_seen.json.part").exists());
    let (ok, out, err) = dart_vln(&[
        "data",
        "verify",
        dest.to_str().unwrap(),
        "--manifest",
        m.to_str().unwrap(),
    ]);
    assert!(ok && out.contains("all 3 files match"), "{out}{err}");
}

#[test]
fn fetch_from_local_folder_and_refuse_altered_mirror_file() {
    let dir = tmp("fetch-local");
    let m = manifest(&dir, &FILES);
    let dest = dir.join("data");
    let (ok, out, err) = fetch(&dest, ["--mirror", shared_data().to_str().unwrap()], &m);
    assert!(ok, "{err}");
    assert!(out.contains("3 fetched (0 resumed)"), "{out}");

    // A mirror with one altered file: that file is named, not written; the others arrive.
    let mirror = dir.join("bad-mirror");
    for f in FILES {
        std::fs::create_dir_all(mirror.join(f).parent().unwrap()).unwrap();
        std::fs::copy(shared_data().join(f), mirror.join(f)).unwrap();
    }
    let mut text = std::fs::read(mirror.join(FILES[2])).unwrap();
    text[10] ^= 1;
    std::fs::write(mirror.join(FILES[2]), text).unwrap();
    let (base, _) = serve(mirror);
    let dest2 = dir.join("data2");
    let (ok, _, err) = fetch(&dest2, ["--mirror", &base], &m);
    assert!(!ok);
    assert!(
        err.contains("8194nk5LbLH_connectivity.json: checksum mismatch"),
        "{err}"
    );
    assert!(!dest2.join(FILES[2]).exists() && !dest2.join(format!("{}.part", FILES[2])).exists());
    assert!(dest2.join(FILES[0]).is_file() && dest2.join(FILES[1]).is_file());
    // A file the mirror lacks is named too.
    let (ok, _, err) = fetch(
        &dest2,
        ["--mirror", dir.join("nowhere").to_str().unwrap()],
        &m,
    );
    assert!(!ok && err.contains("not in mirror"), "{err}");
}

/// `REVERIE/BBoxes.json` exists upstream as one file per viewpoint: a `merge:` rule (here in a
/// `--sources` table pointing at loopback) fetches the connectivity graphs first, then every
/// included viewpoint's file (skipping those already staged), and the merge is byte-identical
/// to the shared file; a missing viewpoint file is named and nothing is written.
#[test]
fn fetch_merges_per_viewpoint_files_into_bboxes_json() {
    let dir = tmp("fetch-merge");
    let real = std::fs::read(shared_data().join("REVERIE/BBoxes.json")).unwrap();
    let all: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&real).unwrap();
    // The upstream layout: BBox/<scan>_<vp>.json, pretty-printed (whitespace must not matter).
    let up = dir.join("upstream/BBox");
    std::fs::create_dir_all(&up).unwrap();
    for (k, v) in &all {
        std::fs::write(
            up.join(format!("{k}.json")),
            serde_json::to_string_pretty(v).unwrap(),
        )
        .unwrap();
    }
    let (up_base, up_log) = serve(dir.join("upstream"));
    let (data_base, _) = serve(shared_data());
    let sources = dir.join("SOURCES");
    std::fs::write(&sources, format!("connectivity/\t{data_base}connectivity/\nREVERIE/BBoxes.json\tmerge:{up_base}BBox/\tper viewpoint\n")).unwrap();
    let conn: Vec<String> = std::fs::read_dir(shared_data().join("connectivity"))
        .unwrap()
        .map(|e| format!("connectivity/{}", e.unwrap().file_name().to_string_lossy()))
        .collect();
    let mut files = vec!["REVERIE/BBoxes.json".to_string()];
    files.extend(conn);
    let m = manifest(&dir, &files.iter().map(String::as_str).collect::<Vec<_>>());
    let dest = dir.join("data");
    // Staged by an earlier, interrupted run: these are not downloaded again.
    let staged = dest.join("REVERIE/BBoxes.json.parts");
    std::fs::create_dir_all(&staged).unwrap();
    let first: Vec<&String> = all.keys().take(50).collect();
    for k in &first {
        std::fs::copy(
            up.join(format!("{k}.json")),
            staged.join(format!("{k}.json")),
        )
        .unwrap();
    }
    let (ok, out, err) = fetch(&dest, ["--sources", sources.to_str().unwrap()], &m);
    assert!(ok, "{err}");
    assert!(out.contains(&format!("{} fetched", files.len())), "{out}");
    assert!(
        std::fs::read(dest.join("REVERIE/BBoxes.json")).unwrap() == real,
        "merge differs from the shared BBoxes.json"
    );
    assert!(!staged.exists(), "staging folder removed after the merge");
    let seen = up_log.lock().unwrap().clone();
    assert_eq!(
        seen.len(),
        all.len() - first.len(),
        "one request per viewpoint not yet staged"
    );
    assert!(
        !seen
            .iter()
            .any(|s| s.starts_with(&format!("BBox/{}.json", first[0]))),
        "staged file re-downloaded"
    );

    // A viewpoint file missing upstream: named, and no BBoxes.json is written.
    let gone = all.keys().nth(777).unwrap();
    std::fs::remove_file(up.join(format!("{gone}.json"))).unwrap();
    let dest2 = dir.join("data2");
    let (ok, _, err) = fetch(&dest2, ["--sources", sources.to_str().unwrap()], &m);
    assert!(!ok);
    assert!(
        err.contains(&format!("REVERIE/BBoxes.json ({gone}.json): HTTP 404")),
        "{err}"
    );
    assert!(!dest2.join("REVERIE/BBoxes.json").exists());
}

/// `REVERIE/REVERIE_train.json` exists upstream only inside a zip archive: a `zip:` rule
/// downloads the archive (resuming a partial one with `Range`), extracts the member with the
/// file's name, checks it and removes the archive; an archive without it is named.
#[test]
fn fetch_extracts_a_file_from_a_zip_archive() {
    use std::io::Write as _;
    let dir = tmp("fetch-zip");
    let rel = "REVERIE/REVERIE_train.json";
    let real = std::fs::read(shared_data().join(rel)).unwrap();
    let up = dir.join("upstream");
    std::fs::create_dir_all(&up).unwrap();
    let write_zip = |path: &Path, members: &[(&str, &[u8])]| {
        let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
        for (name, bytes) in members {
            z.start_file(*name, zip::write::SimpleFileOptions::default())
                .unwrap();
            z.write_all(bytes).unwrap();
        }
        z.finish().unwrap();
    };
    write_zip(
        &up.join("data.zip"),
        &[
            ("data/README.txt", b"episodes"),
            ("data/REVERIE_train.json", &real),
        ],
    );
    write_zip(
        &up.join("other.zip"),
        &[("data/README.txt", b"nothing here")],
    );
    let (base, log) = serve(up.clone());
    let m = manifest(&dir, &[rel]);
    let sources = dir.join("SOURCES");
    std::fs::write(&sources, format!("REVERIE/\tzip:{base}data.zip\tarchive\n")).unwrap();
    let dest = dir.join("data");
    std::fs::create_dir_all(dest.join("REVERIE")).unwrap();
    let archive = std::fs::read(up.join("data.zip")).unwrap();
    std::fs::write(dest.join(format!("{rel}.zip.part")), &archive[..1000]).unwrap();
    let (ok, out, err) = fetch(&dest, ["--sources", sources.to_str().unwrap()], &m);
    assert!(ok, "{err}");
    assert!(out.contains("1 fetched (1 resumed)"), "{out}");
    assert!(log
        .lock()
        .unwrap()
        .contains(&"data.zip range=Some(1000)".to_string()));
    assert!(
        std::fs::read(dest.join(rel)).unwrap() == real,
        "extracted member differs"
    );
    assert!(
        !dest.join(format!("{rel}.zip")).exists() && !dest.join(format!("{rel}.zip.part")).exists(),
        "archive removed"
    );

    std::fs::write(
        &sources,
        format!("REVERIE/\tzip:{base}other.zip\tarchive\n"),
    )
    .unwrap();
    let dest2 = dir.join("data2");
    let (ok, _, err) = fetch(&dest2, ["--sources", sources.to_str().unwrap()], &m);
    assert!(
        !ok && err.contains("REVERIE/REVERIE_train.json: no member named REVERIE_train.json"),
        "{err}"
    );
    assert!(!dest2.join(rel).exists());
}

#[test]
fn every_manifest_file_has_a_source_rule() {
    let (ok, out, err) = dart_vln(&["data", "sources"]);
    assert!(ok, "{err}");
    // Connectivity, R2R, objects and trajectories come from pinned raw URLs; BBoxes.json is
    // merged from per-viewpoint files; REVERIE_train.json is extracted from an archive.
    assert!(out.contains("raw.githubusercontent.com/peteanderson80/Matterport3DSimulator/589d091b111333f9e9f9d6cfd021b2eb68435925/connectivity/scans.txt"), "{out}");
    assert!(out.contains("REVERIE/BBoxes.json\tmerged per viewpoint from https://raw.githubusercontent.com/YuankaiQi/REVERIE/0fe0955705c4c998729c33f59b1a4e965ab86e27/tasks/REVERIE/data/BBox/<scan>_<vp>.json"), "{out}");
    assert!(out.contains("REVERIE/REVERIE_train.json\tfrom the archive https://raw.githubusercontent.com/YuankaiQi/REVERIE/74793fbebaa685654e7cdfea97d578d54f89a0e9/data.zip"), "{out}");
    // The image-derived text: per-view captions and room labels at their pinned commits.
    assert!(out.contains("captions/17DRP5sb8fy.json\thttps://raw.githubusercontent.com/pbw-Berwin/LangNav/f2536e620a05cfba33083b16bc6140eed7213731/img_features/r2r_blip_DETR_vis2text/17DRP5sb8fy.json"), "{out}");
    assert!(out.contains("rooms/vp2room_label.json\thttps://raw.githubusercontent.com/zehao-wang/LAD/0c421c6c1cbd25a25db35c65f6fb6d6c7e7109d1/dataset/REVERIE/annotations/vp2room_label.json"), "{out}");
    assert_eq!(
        out.lines().filter(|l| l.starts_with("captions/")).count(),
        90,
        "{out}"
    );
    assert!(!out.contains("mirror only"), "{out}");
    assert_eq!(
        out.lines().filter(|l| l.contains("\tno rule")).count(),
        0,
        "{out}"
    );
}
