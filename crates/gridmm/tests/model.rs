//! Config presets, the DUET fusion rule, and differentiability of the whole forward pass.
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gridmm::model::{GridFeatures, GridItem, NavigationInputs, PanoramaInputs};
use gridmm::{fuse_logits, GridMM, GridMMConfig};

fn count(cfg: &GridMMConfig) -> (usize, usize) {
    let w = gridmm::weights::expected_weights(cfg).unwrap();
    (w.len(), w.iter().map(|(_, s)| s.iter().product::<usize>()).sum())
}

#[test]
fn full_config_matches_upstream_checkpoint_size() {
    let (n, p) = count(&GridMMConfig::full());
    assert_eq!(n, 373, "R2R tensors");
    assert!((p as f64 / 1e6 - 161.0).abs() < 0.1, "R2R params {p}");
    let (n, p) = count(&GridMMConfig::full_reverie());
    assert_eq!(n, 379, "REVERIE tensors");
    assert!((p as f64 / 1e6 - 161.6).abs() < 0.1, "REVERIE params {p}");
    let w = gridmm::weights::expected_weights(&GridMMConfig::full()).unwrap();
    let get = |k: &str| w.iter().find(|(n, _)| n == k).map(|(_, s)| s.clone());
    assert_eq!(get("img_embeddings.pano_encoder.layers.1.self_attn.in_proj_weight"), Some(vec![2304, 768]));
    assert_eq!(get("sap_fuse_linear.net.0.weight"), Some(vec![768, 1536]));
    assert_eq!(get("global_encoder.gmap_step_embeddings.weight"), Some(vec![100, 768]));
    assert_eq!(get("local_encoder.vp_pos_embeddings.0.weight"), Some(vec![768, 14]));
    assert_eq!(get("local_encoder.encoder.x_layers.3.visn_output.dense.weight"), Some(vec![768, 3072]));
    assert_eq!(get("og_head.net.0.weight"), None);
}

#[test]
fn config_json_ignores_unknown_keys_and_validates() {
    let v = serde_json::json!({
        "hidden_size": 32, "num_attention_heads": 2, "intermediate_size": 64, "vocab_size": 10,
        "max_position_embeddings": 8, "grid_feat_size": 8, "max_action_steps": 4, "image_feat_size": 8,
        "angle_feat_size": 4, "num_l_layers": 1, "num_pano_layers": 1, "num_x_layers": 1,
        "some_future_flag": [1, 2, 3]
    });
    let c = GridMMConfig::from_json_value(&v).unwrap();
    assert_eq!((c.grid_cells, c.obj_feat_size, c.layer_norm_eps), (196, 0, 1e-12));
    let mut bad = v.clone();
    bad["num_attention_heads"] = serde_json::json!(3);
    assert!(GridMMConfig::from_json_value(&bad).is_err());
    GridMMConfig::tiny().validate().unwrap();
}

fn ids(v: &[Option<&str>]) -> Vec<Option<String>> {
    v.iter().map(|x| x.map(str::to_string)).collect()
}

#[test]
fn fusion_adds_candidate_or_backtrack_mass() {
    let dev = Device::Cpu;
    let ninf = f32::NEG_INFINITY;
    // nodes: STOP, visited a, unvisited c1 (a candidate), unvisited far (not a candidate)
    let global = Tensor::new(&[[1.0f32, ninf, 2.0, 3.0]], &dev).unwrap();
    // local tokens: STOP, cand c1, cand a (visited -> backtrack), non-candidate view
    let local = Tensor::new(&[[0.5f32, 0.25, 4.0, ninf]], &dev).unwrap();
    let visited = Tensor::new(&[[0u8, 1, 0, 0]], &dev).unwrap();
    let fused = fuse_logits(
        &global,
        &local,
        &[ids(&[None, Some("a"), Some("c1"), Some("far")])],
        &visited,
        &[ids(&[None, Some("c1"), Some("a"), None])],
    )
    .unwrap()
    .to_vec2::<f32>()
    .unwrap();
    assert_eq!(fused, vec![vec![1.5, ninf, 2.25, 7.0]]);
}

/// A tiny model built on a VarMap trains: gradients reach the text encoder, the panorama
/// encoder and the grid projections through the segment softmax.
#[test]
fn forward_pass_is_differentiable() {
    let dev = Device::Cpu;
    let cfg = GridMMConfig { obj_feat_size: 0, ..GridMMConfig::tiny() };
    let vm = VarMap::new();
    let model = GridMM::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let (b, l) = (1usize, 6usize);
    let txt_ids = Tensor::new(&[[1u32, 5, 9, 3, 7, 2]], &dev).unwrap();
    let txt_masks = Tensor::ones((b, l), DType::U8, &dev).unwrap();
    let txt = model.forward_language(&txt_ids, &txt_masks).unwrap();
    let nv = 5;
    let pano_in = PanoramaInputs {
        view_img_fts: Tensor::randn(0f32, 1.0, (b, nv, cfg.image_feat_size), &dev).unwrap(),
        obj_img_fts: None,
        loc_fts: Tensor::randn(0f32, 1.0, (b, nv, cfg.angle_feat_size + 3), &dev).unwrap(),
        nav_types: Tensor::new(&[[1u32, 1, 0, 0, 0]], &dev).unwrap(),
        view_lens: vec![nv],
        obj_lens: vec![],
    };
    let (pano, _) = model.forward_panorama(&pano_in).unwrap();
    let text = model.text_context(&txt, &txt_masks).unwrap();
    let h = cfg.hidden_size;
    let n_p = 12;
    let inp = NavigationInputs {
        gmap_img_embeds: Tensor::randn(0f32, 1.0, (b, 4, h), &dev).unwrap(),
        gmap_step_ids: Tensor::new(&[[0u32, 1, 0, 0]], &dev).unwrap(),
        gmap_pos_fts: Tensor::randn(0f32, 1.0, (b, 4, cfg.angle_feat_size + 3), &dev).unwrap(),
        gmap_masks: Tensor::ones((b, 4), DType::U8, &dev).unwrap(),
        gmap_visited_masks: Tensor::new(&[[0u8, 1, 0, 0]], &dev).unwrap(),
        gmap_vpids: vec![ids(&[None, Some("a"), Some("b"), Some("c")])],
        vp_img_embeds: Tensor::cat(&[&Tensor::zeros((b, 1, h), DType::F32, &dev).unwrap(), &pano], 1).unwrap(),
        vp_pos_fts: Tensor::randn(0f32, 1.0, (b, nv + 1, 2 * cfg.angle_feat_size + 6), &dev).unwrap(),
        vp_masks: Tensor::ones((b, nv + 1), DType::U8, &dev).unwrap(),
        vp_nav_masks: Tensor::new(&[[1u8, 1, 1, 0, 0, 0]], &dev).unwrap(),
        vp_obj_masks: None,
        vp_cand_vpids: vec![ids(&[None, Some("b"), Some("a"), None, None, None])],
        grid: vec![GridItem {
            features: GridFeatures::Raw(Tensor::randn(0f32, 1.0, (n_p, cfg.grid_feat_size), &dev).unwrap()),
            cell_ids: vec![0, 0, 0, 5, 5, -1, 7, 7, 7, 7, 190, 3],
            memory_weights: Some(vec![0.9, 0.5, 0.35, 1.0, 0.6, 0.7, 0.4, 0.8, 0.9, 0.36, 0.5, 0.5]),
        }],
        gridmap_pos_fts: Tensor::randn(0f32, 1.0, (b, cfg.grid_cells, 5), &dev).unwrap(),
    };
    let out = model.forward_navigation(&text, &inp).unwrap();
    let fused: Vec<f32> = out.fused_logits.flatten_all().unwrap().to_vec1().unwrap();
    assert!(fused[1].is_infinite() && fused.iter().enumerate().all(|(j, x)| j == 1 || x.is_finite()), "{fused:?}");
    // Cross-entropy towards node 2 over the finite logits.
    let logits = out.fused_logits.narrow(1, 2, 2).unwrap();
    let loss = (candle_nn::ops::log_softmax(&logits, 1).unwrap().narrow(1, 0, 1).unwrap().sum_all().unwrap() * -1.0).unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for name in [
        "text_proj.weight",
        "grid_proj.weight",
        "lang_encoder.layer.0.attention.self.query.weight",
        "img_embeddings.pano_encoder.layers.0.self_attn.in_proj_weight",
        "grid_encoder.layers.0.norm1.weight",
        "local_encoder.encoder.x_layers.0.visual_attention.att.key.weight",
        "global_sap_head.net.3.weight",
        "sap_fuse_linear.net.0.weight",
    ] {
        let var = data.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let n = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(n.is_finite() && n > 0.0, "{name}: |grad|² = {n}");
    }
}

#[test]
fn text_features_replace_word_embeddings() {
    let mut cfg = gridmm::GridMMConfig::tiny();
    cfg.text_feature_size = 24;
    cfg.vocab_size = 1;
    let names: Vec<String> = gridmm::weights::expected_weights(&cfg).unwrap().into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().any(|n| n == "text_in.weight"), "text_in is a weight of this config");
    let (model, _) = gridmm::bench::random_model(&cfg, &candle_core::Device::Cpu).unwrap();
    let dev = candle_core::Device::Cpu;
    let feats = candle_core::Tensor::randn(0f32, 1.0, (2, 7, 24), &dev).unwrap();
    let masks = candle_core::Tensor::ones((2, 7), candle_core::DType::U8, &dev).unwrap();
    let out = model.forward_text_features(&feats, &masks).unwrap();
    assert_eq!(out.dims(), [2, 7, cfg.hidden_size]);
    let wrong = candle_core::Tensor::randn(0f32, 1.0, (2, 7, 23), &dev).unwrap();
    let err = model.forward_text_features(&wrong, &masks).unwrap_err().to_string();
    assert!(err.contains("text_feature_size 24"), "{err}");
    let (ids_model, _) = gridmm::bench::random_model(&gridmm::GridMMConfig::tiny(), &dev).unwrap();
    assert!(ids_model.forward_text_features(&feats, &masks).is_err(), "an ids model has no text_in");
}
