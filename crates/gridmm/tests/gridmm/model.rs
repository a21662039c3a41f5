//! Config presets, the DUET fusion rule, and differentiability of the whole forward pass.
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gridmm::model::{GridFeatures, GridItem, NavigationInputs, PanoramaInputs};
use gridmm::{fuse_logits, GridMM, GridMMConfig};

fn count(cfg: &GridMMConfig) -> (usize, usize) {
    let w = gridmm::weights::expected_weights(cfg).unwrap();
    (
        w.len(),
        w.iter().map(|(_, s)| s.iter().product::<usize>()).sum(),
    )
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
    assert_eq!(
        get("img_embeddings.pano_encoder.layers.1.self_attn.in_proj_weight"),
        Some(vec![2304, 768])
    );
    assert_eq!(get("sap_fuse_linear.net.0.weight"), Some(vec![768, 1536]));
    assert_eq!(
        get("global_encoder.gmap_step_embeddings.weight"),
        Some(vec![100, 768])
    );
    assert_eq!(
        get("local_encoder.vp_pos_embeddings.0.weight"),
        Some(vec![768, 14])
    );
    assert_eq!(
        get("local_encoder.encoder.x_layers.3.visn_output.dense.weight"),
        Some(vec![768, 3072])
    );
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
    assert_eq!(
        (c.grid_cells, c.obj_feat_size, c.layer_norm_eps),
        (196, 0, 1e-12)
    );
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
    let cfg = GridMMConfig {
        obj_feat_size: 0,
        ..GridMMConfig::tiny()
    };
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
        vp_img_embeds: Tensor::cat(
            &[&Tensor::zeros((b, 1, h), DType::F32, &dev).unwrap(), &pano],
            1,
        )
        .unwrap(),
        vp_pos_fts: Tensor::randn(0f32, 1.0, (b, nv + 1, 2 * cfg.angle_feat_size + 6), &dev)
            .unwrap(),
        vp_masks: Tensor::ones((b, nv + 1), DType::U8, &dev).unwrap(),
        vp_nav_masks: Tensor::new(&[[1u8, 1, 1, 0, 0, 0]], &dev).unwrap(),
        vp_obj_masks: None,
        vp_obj_text_match: None,
        vp_cand_vpids: vec![ids(&[None, Some("b"), Some("a"), None, None, None])],
        grid: vec![GridItem {
            features: GridFeatures::Raw(
                Tensor::randn(0f32, 1.0, (n_p, cfg.grid_feat_size), &dev).unwrap(),
            ),
            cell_ids: vec![0, 0, 0, 5, 5, -1, 7, 7, 7, 7, 190, 3],
            log_priors: Some(
                [
                    0.9f32, 0.5, 0.35, 1.0, 0.6, 0.7, 0.4, 0.8, 0.9, 0.36, 0.5, 0.5,
                ]
                .iter()
                .map(|w| w.ln())
                .collect(),
            ),
        }],
        gridmap_pos_fts: Tensor::randn(0f32, 1.0, (b, cfg.grid_cells, 5), &dev).unwrap(),
        grid_padding: gridmm::GridPadding::Upstream,
    };
    let out = model.forward_navigation(&text, &inp).unwrap();
    let fused: Vec<f32> = out.fused_logits.flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        fused[1].is_infinite()
            && fused
                .iter()
                .enumerate()
                .all(|(j, x)| j == 1 || x.is_finite()),
        "{fused:?}"
    );
    // Cross-entropy towards node 2 over the finite logits.
    let logits = out.fused_logits.narrow(1, 2, 2).unwrap();
    let loss = (candle_nn::ops::log_softmax(&logits, 1)
        .unwrap()
        .narrow(1, 0, 1)
        .unwrap()
        .sum_all()
        .unwrap()
        * -1.0)
        .unwrap();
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
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let n = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(n.is_finite() && n > 0.0, "{name}: |grad|² = {n}");
    }
}

#[test]
fn text_features_replace_word_embeddings() {
    let mut cfg = gridmm::GridMMConfig::tiny();
    cfg.text_feature_size = 24;
    cfg.vocab_size = 1;
    let names: Vec<String> = gridmm::weights::expected_weights(&cfg)
        .unwrap()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert!(
        names.iter().any(|n| n == "text_in.weight"),
        "text_in is a weight of this config"
    );
    let (model, _) = gridmm::bench::random_model(&cfg, &candle_core::Device::Cpu).unwrap();
    let dev = candle_core::Device::Cpu;
    let feats = candle_core::Tensor::randn(0f32, 1.0, (2, 7, 24), &dev).unwrap();
    let masks = candle_core::Tensor::ones((2, 7), candle_core::DType::U8, &dev).unwrap();
    let out = model.forward_text_features(&feats, &masks).unwrap();
    assert_eq!(out.dims(), [2, 7, cfg.hidden_size]);
    let wrong = candle_core::Tensor::randn(0f32, 1.0, (2, 7, 23), &dev).unwrap();
    let err = model
        .forward_text_features(&wrong, &masks)
        .unwrap_err()
        .to_string();
    assert!(err.contains("text_feature_size 24"), "{err}");
    let (ids_model, _) = gridmm::bench::random_model(&gridmm::GridMMConfig::tiny(), &dev).unwrap();
    assert!(
        ids_model.forward_text_features(&feats, &masks).is_err(),
        "an ids model has no text_in"
    );
}

/// `og_text_match` adds `og_match_scale · cos(name, sentence)` to the object logits (and
/// nothing else), refuses to run without the match input, and trains its scale.
#[test]
fn og_text_match_adds_the_scaled_name_cosine() {
    let dev = Device::Cpu;
    let (tf, of) = (8usize, 10usize);
    let bad = GridMMConfig {
        og_text_match: true,
        text_feature_size: tf,
        obj_feat_size: 4,
        vocab_size: 1,
        ..GridMMConfig::tiny()
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("og_text_match"));
    let cfg = GridMMConfig {
        og_text_match: true,
        text_feature_size: tf,
        obj_feat_size: of,
        vocab_size: 1,
        ..GridMMConfig::tiny()
    };
    cfg.validate().unwrap();
    let vm = VarMap::new();
    let model = GridMM::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let feats = Tensor::randn(0f32, 1.0, (1, 5, tf), &dev).unwrap();
    let masks = Tensor::new(&[[1u8, 1, 1, 1, 0]], &dev).unwrap();
    let txt = model.forward_text_features(&feats, &masks).unwrap();
    let text = model.text_context(&txt, &masks).unwrap();
    let objs = Tensor::randn(0f32, 1.0, (1, 2, of), &dev).unwrap();
    assert!(
        model.object_text_match(&text, &objs).is_err(),
        "no sentence vector yet"
    );
    let text = text.with_text_features(&feats, &masks).unwrap();
    let matched: Vec<f32> = model
        .object_text_match(&text, &objs)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    // By hand: unit mean of the 4 unmasked tokens against each unit name (first tf dims).
    let f: Vec<Vec<f32>> = feats.squeeze(0).unwrap().to_vec2().unwrap();
    let mean: Vec<f32> = (0..tf)
        .map(|k| f[..4].iter().map(|r| r[k]).sum::<f32>() / 4.0)
        .collect();
    let unit = |v: &[f32]| {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect::<Vec<f32>>()
    };
    let s = unit(&mean);
    let o: Vec<Vec<f32>> = objs.squeeze(0).unwrap().to_vec2().unwrap();
    for (j, row) in o.iter().enumerate() {
        let want: f32 = unit(&row[..tf]).iter().zip(&s).map(|(a, b)| a * b).sum();
        assert!(
            (matched[j] - want).abs() < 1e-5,
            "object {j}: {} vs {want}",
            matched[j]
        );
    }

    let nv = 3;
    let pano_in = PanoramaInputs {
        view_img_fts: Tensor::randn(0f32, 1.0, (1, nv, cfg.image_feat_size), &dev).unwrap(),
        obj_img_fts: Some(objs.clone()),
        loc_fts: Tensor::randn(0f32, 1.0, (1, nv + 2, cfg.angle_feat_size + 3), &dev).unwrap(),
        nav_types: Tensor::new(&[[1u32, 0, 0, 2, 2]], &dev).unwrap(),
        view_lens: vec![nv],
        obj_lens: vec![2],
    };
    let (pano, _) = model.forward_panorama(&pano_in).unwrap();
    let h = cfg.hidden_size;
    let m = nv + 3;
    let with = |vp_obj_text_match: Option<Tensor>| NavigationInputs {
        gmap_img_embeds: Tensor::ones((1, 3, h), DType::F32, &dev).unwrap(),
        gmap_step_ids: Tensor::new(&[[0u32, 1, 0]], &dev).unwrap(),
        gmap_pos_fts: Tensor::ones((1, 3, cfg.angle_feat_size + 3), DType::F32, &dev).unwrap(),
        gmap_masks: Tensor::ones((1, 3), DType::U8, &dev).unwrap(),
        gmap_visited_masks: Tensor::new(&[[0u8, 1, 0]], &dev).unwrap(),
        gmap_vpids: vec![ids(&[None, Some("a"), Some("b")])],
        vp_img_embeds: Tensor::cat(
            &[&Tensor::zeros((1, 1, h), DType::F32, &dev).unwrap(), &pano],
            1,
        )
        .unwrap(),
        vp_pos_fts: Tensor::ones((1, m, 2 * cfg.angle_feat_size + 6), DType::F32, &dev).unwrap(),
        vp_masks: Tensor::ones((1, m), DType::U8, &dev).unwrap(),
        vp_nav_masks: Tensor::new(&[[1u8, 1, 0, 0, 0, 0]], &dev).unwrap(),
        vp_obj_masks: Some(Tensor::new(&[[0u8, 0, 0, 0, 1, 1]], &dev).unwrap()),
        vp_obj_text_match,
        vp_cand_vpids: vec![ids(&[None, Some("b"), None, None, None, None])],
        grid: vec![GridItem {
            features: GridFeatures::Raw(
                Tensor::ones((2, cfg.grid_feat_size), DType::F32, &dev).unwrap(),
            ),
            cell_ids: vec![0, 3],
            log_priors: None,
        }],
        gridmap_pos_fts: Tensor::ones((1, cfg.grid_cells, 5), DType::F32, &dev).unwrap(),
        grid_padding: gridmm::GridPadding::Upstream,
    };
    let err = model
        .forward_navigation(&text, &with(None))
        .unwrap_err()
        .to_string();
    assert!(err.contains("vp_obj_text_match"), "{err}");
    let pad = |v: [f32; 2]| Tensor::new(&[[0f32, 0.0, 0.0, 0.0, v[0], v[1]]], &dev).unwrap();
    let base = model
        .forward_navigation(&text, &with(Some(pad([0.0, 0.0]))))
        .unwrap();
    let out = model
        .forward_navigation(&text, &with(Some(pad([matched[0], matched[1]]))))
        .unwrap();
    let (b0, o1): (Vec<f32>, Vec<f32>) = (
        base.obj_logits
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap(),
        out.obj_logits
            .as_ref()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap(),
    );
    assert!(
        b0[..4].iter().chain(&o1[..4]).all(|x| x.is_infinite()),
        "only object tokens are scored"
    );
    for j in 0..2 {
        assert!(
            (o1[4 + j] - b0[4 + j] - 10.0 * matched[j]).abs() < 1e-4,
            "object {j}: {} - {} vs 10·{}",
            o1[4 + j],
            b0[4 + j],
            matched[j]
        );
    }
    let loss = (candle_nn::ops::log_softmax(&out.obj_logits.unwrap().narrow(1, 4, 2).unwrap(), 1)
        .unwrap()
        .narrow(1, 0, 1)
        .unwrap()
        .sum_all()
        .unwrap()
        * -1.0)
        .unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let g = grads
        .get(
            data.get("og_match_scale")
                .expect("a trainable scale")
                .as_tensor(),
        )
        .expect("gradient for og_match_scale");
    assert!(
        g.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn tiny_panorama(cfg: &GridMMConfig, dev: &Device) -> PanoramaInputs {
    let (b, nv) = (2usize, 5usize);
    PanoramaInputs {
        view_img_fts: Tensor::randn(0f32, 1.0, (b, nv, cfg.image_feat_size), dev).unwrap(),
        obj_img_fts: None,
        loc_fts: Tensor::randn(0f32, 1.0, (b, nv, cfg.angle_feat_size + 3), dev).unwrap(),
        nav_types: Tensor::new(&[[1u32, 1, 0, 0, 0], [1, 0, 0, 0, 0]], dev).unwrap(),
        view_lens: vec![nv, 3],
        obj_lens: vec![],
    }
}

/// `image_feat_groups`: one group spanning every column is upstream's single `img_linear` +
/// `img_layer_norm` under other names; with several groups each one's columns reach the
/// output, and widths that do not add up are refused.
#[test]
fn grouped_view_embedding() {
    let dev = Device::Cpu;
    let single = GridMMConfig {
        obj_feat_size: 0,
        ..GridMMConfig::tiny()
    };
    let one = GridMMConfig {
        image_feat_groups: vec![single.image_feat_size],
        ..single.clone()
    };
    let vm = VarMap::new();
    GridMM::new(&one, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let grouped: std::collections::HashMap<String, Tensor> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect();
    assert!(grouped.contains_key("img_embeddings.img_group_linear.0.weight"));
    assert!(!grouped.contains_key("img_embeddings.img_linear.weight"));
    let renamed = grouped
        .iter()
        .map(|(k, v)| {
            let k = k
                .replace("img_group_linear.0.", "img_linear.")
                .replace("img_group_layer_norm.0.", "img_layer_norm.");
            (k, v.clone())
        })
        .collect();
    let m_one = GridMM::new(&one, VarBuilder::from_tensors(grouped, DType::F32, &dev)).unwrap();
    let m_single =
        GridMM::new(&single, VarBuilder::from_tensors(renamed, DType::F32, &dev)).unwrap();
    let inp = tiny_panorama(&single, &dev);
    let (a, _) = m_one.forward_panorama(&inp).unwrap();
    let (b, _) = m_single.forward_panorama(&inp).unwrap();
    let d = max_abs_diff(&a, &b);
    assert!(d < 1e-6, "one group vs single linear: max diff {d}");

    // Two groups: changing the columns of either one changes the embedding.
    let w = single.image_feat_size;
    let two = GridMMConfig {
        image_feat_groups: vec![w - 3, 3],
        ..single.clone()
    };
    let vm = VarMap::new();
    let m = GridMM::new(&two, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let inp = tiny_panorama(&two, &dev);
    let (base, _) = m.forward_panorama(&inp).unwrap();
    for cols in [0..w - 3, w - 3..w] {
        let mut x = inp
            .view_img_fts
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (i, v) in x.iter_mut().enumerate() {
            if cols.contains(&(i % w)) {
                *v += 1.0;
            }
        }
        let moved = PanoramaInputs {
            view_img_fts: Tensor::from_vec(x, inp.view_img_fts.dims(), &dev).unwrap(),
            ..inp.clone()
        };
        let (out, _) = m.forward_panorama(&moved).unwrap();
        let d = max_abs_diff(&out, &base);
        assert!(d > 1e-3, "columns {cols:?} do not reach the embedding");
    }
    let names: Vec<String> = gridmm::weights::expected_weights(&two)
        .unwrap()
        .into_iter()
        .map(|(n, _)| n)
        .filter(|n| n.contains("img_group"))
        .collect();
    assert_eq!(names.len(), 8, "{names:?}");

    for (groups, obj) in [(vec![w], w), (vec![w - 1], 0), (vec![w, 0], 0)] {
        let c = GridMMConfig {
            image_feat_groups: groups.clone(),
            obj_feat_size: obj,
            ..single.clone()
        };
        assert!(c.validate().is_err(), "{groups:?} (objects {obj}) accepted");
    }
    let ok = GridMMConfig {
        obj_feat_size: w + 1,
        ..two.clone()
    };
    ok.validate().unwrap();
}
