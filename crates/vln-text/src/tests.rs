//! MiniLM against the PyTorch reference (`../shared/fixtures/minilm-reference`), and errors.

use crate::MiniLm;
use std::path::{Path, PathBuf};

fn encoder_dir() -> PathBuf {
    vln_data::locate_text_encoder(None)
        .expect("text encoder (../shared/models/minilm-l6) is required for this test")
}

fn read_f32(t: &safetensors::tensor::TensorView) -> Vec<f32> {
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn read_i64(t: &safetensors::tensor::TensorView) -> Vec<i64> {
    t.data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn minilm_matches_the_pytorch_reference() {
    let shared = vln_data::shared_dir().expect("../shared is required for this test");
    let refdir = shared.join("fixtures/minilm-reference");
    let bytes = std::fs::read(refdir.join("reference.safetensors"))
        .expect("minilm-reference fixture is required");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(refdir.join("meta.json")).unwrap()).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (ids_t, mask_t) = (
        st.tensor("input_ids").unwrap(),
        st.tensor("attention_mask").unwrap(),
    );
    let (b, l) = (ids_t.shape()[0], ids_t.shape()[1]);
    let ids: Vec<u32> = read_i64(&ids_t).into_iter().map(|x| x as u32).collect();
    let mask: Vec<f32> = read_i64(&mask_t).into_iter().map(|x| x as f32).collect();
    let want_h = read_f32(&st.tensor("last_hidden_state").unwrap());
    let want_p = read_f32(&st.tensor("mean_pooled_normalized").unwrap());

    let m = MiniLm::load(&encoder_dir()).unwrap();
    let dev = m.device().clone();
    let idt = candle_core::Tensor::from_vec(ids, (b, l), &dev).unwrap();
    let mt = candle_core::Tensor::from_vec(mask.clone(), (b, l), &dev).unwrap();
    let h = m.encode(&idt, &mt).unwrap();
    assert_eq!(h.dims(), &[b, l, 384]);
    let got_h: Vec<f32> = h.flatten_all().unwrap().to_vec1().unwrap();
    let mut max_h = 0f32;
    for i in 0..b * l {
        if mask[i] == 1.0 {
            for k in 0..384 {
                max_h = max_h.max((got_h[i * 384 + k] - want_h[i * 384 + k]).abs());
            }
        }
    }
    let pooled = MiniLm::mean_pool_normalize(&h, &mt).unwrap();
    let got_p: Vec<f32> = pooled.flatten_all().unwrap().to_vec1().unwrap();
    let max_p = got_p
        .iter()
        .zip(&want_p)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // One sentence at a time (no padding), as the cache embeds names.
    let sents: Vec<&str> = meta["sentences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    let single = m.sentence_embeddings(&sents).unwrap();
    let max_s = single
        .iter()
        .flatten()
        .zip(&want_p)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("max |Δ| last_hidden_state {max_h:.2e}, pooled (batched) {max_p:.2e}, pooled (one by one) {max_s:.2e}");
    assert!(max_h <= 1e-4, "last_hidden_state max |Δ| {max_h}");
    assert!(max_p <= 1e-4, "mean_pooled_normalized max |Δ| {max_p}");
    assert!(max_s <= 1e-4, "sentence_embeddings max |Δ| {max_s}");
    // Batched by equal length (with the sentences twice, so groups have several rows), in
    // input order, against the one-by-one embeddings.
    let twice: Vec<&str> = sents.iter().chain(sents.iter()).copied().collect();
    let mut calls = 0;
    let batched = m
        .sentence_embeddings_batched(&twice, 3, &mut |_| calls += 1)
        .unwrap();
    assert_eq!(batched.len(), twice.len());
    assert!(calls >= twice.len().div_ceil(3));
    let max_b = batched
        .iter()
        .zip(single.iter().chain(single.iter()))
        .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
        .fold(0f32, f32::max);
    assert!(max_b <= 1e-5, "batched vs one by one max |Δ| {max_b}");
}

#[test]
fn missing_encoder_files_are_named() {
    let err = MiniLm::load(Path::new("/nonexistent/minilm"))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("/nonexistent/minilm/config.json"), "{err}");
}

/// A run that read part of a shared disk cache and encoded more adds to the file: the entries
/// it never read stay, with the same values.
#[test]
fn saving_keeps_the_entries_it_did_not_read() {
    use crate::{MiniLmText, TextFeatures};
    let dir = std::env::temp_dir().join(format!("vln-text-cache-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("text.safetensors");
    let first = MiniLmText::load(&encoder_dir()).unwrap();
    first
        .precompute(&["walk past the sofa", "stop at the door"], 80, &|_| {})
        .unwrap();
    first.save_disk(&path, 80).unwrap();

    // A second run reads one entry, encodes a new text and saves.
    let part = MiniLmText::load(&encoder_dir()).unwrap();
    assert_eq!(part.load_disk(&path, &["stop at the door"], 80).unwrap(), 1);
    part.features("turn left", 80).unwrap();
    part.save_disk(&path, 80).unwrap();

    let all = ["walk past the sofa", "stop at the door", "turn left"];
    let later = MiniLmText::load(&encoder_dir()).unwrap();
    assert_eq!(later.load_disk(&path, &all, 80).unwrap(), 3);
    let unread = |t: &MiniLmText| -> Vec<f32> {
        t.features("walk past the sofa", 80)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    assert_eq!(unread(&later), unread(&first));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A garbled disk cache is an error naming the file, on reading and on saving over it.
#[test]
fn a_garbled_disk_cache_is_named() {
    use crate::MiniLmText;
    let dir = std::env::temp_dir().join(format!("vln-text-garbled-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("text.safetensors");
    std::fs::write(&path, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\": not json}").unwrap();
    let text = MiniLmText::load(&encoder_dir()).unwrap();
    let err = text
        .load_disk(&path, &["turn left"], 80)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&path.display().to_string()), "{err}");
    let err = text.save_disk(&path, 80).unwrap_err().to_string();
    assert!(err.contains(&path.display().to_string()), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
