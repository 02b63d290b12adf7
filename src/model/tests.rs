//! Tests of the assembled network on a tiny config (fast in debug builds).

use candle_core::{Device, Tensor};

use super::ops::take_flop_count;
use super::test_util::max_abs_diff;
use super::*;

/// 16×16 input, patch 4 (4×4 grid), width 32, 2 + 2 blocks.
fn tiny() -> ModelConfig {
    ModelConfig {
        image_height: 16,
        image_width: 16,
        patch_size: 4,
        enc_dim: 32,
        enc_depth: 2,
        enc_heads: 2,
        dec_dim: 24,
        dec_depth: 2,
        dec_heads: 2,
        mlp_ratio: 2,
        layer_norm_eps: 1e-6,
        dpt_hooks: [1, 1, 2, 2],
        dpt_layer_dims: [8, 8, 16, 16],
        dpt_features: 8,
        dpt_head_hidden: 4,
        ray_head_hidden: 16,
        time_embed_scale: 10.0,
    }
}

/// A deterministic pseudo-random raymap-like pattern.
fn pattern(len: usize, salt: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i * 7919 + salt * 104_729) % 1000) as f32) / 1000.0)
        .collect()
}

fn images(cfg: &ModelConfig, frames: usize, salt: usize) -> Tensor {
    let len = frames * 3 * cfg.image_height * cfg.image_width;
    Tensor::from_vec(
        pattern(len, salt),
        (frames, 3, cfg.image_height, cfg.image_width),
        &Device::Cpu,
    )
    .expect("image tensor")
}

fn full_metadata(cfg: &ModelConfig, frames: usize) -> Vec<FrameMetadata> {
    let pixels = cfg.image_height * cfg.image_width;
    (0..frames)
        .map(|i| FrameMetadata {
            frame_index: i * 3 + 1,
            camera_id: Some(i % 3 + 10),
            time_s: Some(i as f64 * 0.05),
            rig_raymap: Some(pattern(pixels * 6, i)),
        })
        .collect()
}

fn input(cfg: &ModelConfig, frames: usize) -> ModelInput {
    ModelInput {
        images: images(cfg, frames, 1),
        frames: full_metadata(cfg, frames),
    }
}

fn prediction_diff(a: &Prediction, b: &Prediction) -> f32 {
    [
        max_abs_diff(&a.pointmap, &b.pointmap),
        max_abs_diff(&a.confidence, &b.confidence),
        max_abs_diff(&a.pose_raymap, &b.pose_raymap),
        max_abs_diff(&a.rig_raymap, &b.rig_raymap),
    ]
    .into_iter()
    .fold(0.0, f32::max)
}

fn check_shapes(cfg: &ModelConfig, frames: usize) {
    let model = Rig3r::new_random(cfg, 7, &Device::Cpu).expect("model");
    let out = model.forward(&input(cfg, frames)).expect("forward");
    let (h, w) = (cfg.image_height, cfg.image_width);
    assert_eq!(out.pointmap.dims(), &[frames, h, w, 3]);
    assert_eq!(out.confidence.dims(), &[frames, h, w]);
    assert_eq!(out.pose_raymap.dims(), &[frames, h, w, 6]);
    assert_eq!(out.rig_raymap.dims(), &[frames, h, w, 6]);
    let per_frame = out.to_frames().expect("to_frames");
    assert_eq!(per_frame.len(), frames);
    for frame in &per_frame {
        assert_eq!((frame.height, frame.width), (h, w));
        assert_eq!(frame.pointmap.len(), h * w * 3);
        assert_eq!(frame.confidence.len(), h * w);
        assert!(frame.confidence.iter().all(|&c| c > 1.0 && c.is_finite()));
        for raymap in [&frame.pose_raymap, &frame.rig_raymap] {
            assert_eq!(raymap.len(), h * w * 6);
            for pixel in raymap.chunks_exact(6) {
                let norm = pixel[..3].iter().map(|v| v * v).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-4, "ray norm {norm}");
            }
            // The centre is one value per frame, replicated over pixels.
            assert!(raymap.chunks_exact(6).all(|p| p[3..] == raymap[3..6]));
        }
    }
}

#[test]
fn output_shapes_for_1_2_5_and_24_frames() {
    for frames in [1, 2, 5, 24] {
        check_shapes(&tiny(), frames);
    }
}

#[test]
fn small_preset_output_shapes() {
    check_shapes(&ModelConfig::small(), 2);
}

#[test]
fn any_subset_of_metadata_may_be_absent() {
    let cfg = tiny();
    let model = Rig3r::new_random(&cfg, 3, &Device::Cpu).expect("model");
    // Frame i drops the fields whose bit is set in i: all 8 combinations.
    let mut window = input(&cfg, 8);
    for (i, frame) in window.frames.iter_mut().enumerate() {
        if i & 1 != 0 {
            frame.camera_id = None;
        }
        if i & 2 != 0 {
            frame.time_s = None;
        }
        if i & 4 != 0 {
            frame.rig_raymap = None;
        }
    }
    let out = model.forward(&window).expect("forward");
    for frame in out.to_frames().expect("frames") {
        assert!(frame.pointmap.iter().all(|v| v.is_finite()));
        assert!(frame.pose_raymap.iter().all(|v| v.is_finite()));
    }
    // Everything absent at once also works.
    for frame in &mut window.frames {
        *frame = FrameMetadata {
            frame_index: frame.frame_index,
            ..Default::default()
        };
    }
    model.forward(&window).expect("forward without metadata");
}

#[test]
fn same_input_gives_identical_output() {
    let cfg = tiny();
    let window = input(&cfg, 3);
    let model = Rig3r::new_random(&cfg, 11, &Device::Cpu).expect("model");
    let first = model.forward(&window).expect("forward");
    let second = model.forward(&window).expect("forward");
    assert_eq!(prediction_diff(&first, &second), 0.0);
    // Same seed, same weights; another seed, other weights.
    let again = Rig3r::new_random(&cfg, 11, &Device::Cpu).expect("model");
    assert_eq!(
        prediction_diff(&first, &again.forward(&window).expect("fwd")),
        0.0
    );
    let other = Rig3r::new_random(&cfg, 12, &Device::Cpu).expect("model");
    assert!(prediction_diff(&first, &other.forward(&window).expect("fwd")) > 1e-3);
}

#[test]
fn permuting_frames_permutes_outputs() {
    let cfg = tiny();
    let frames = 5;
    let model = Rig3r::new_random(&cfg, 5, &Device::Cpu).expect("model");
    let window = input(&cfg, frames);
    // New position i holds old frame order[i]; the first frame stays first.
    let order: Vec<u32> = vec![0, 3, 1, 4, 2];
    let index = Tensor::new(order.as_slice(), &Device::Cpu).expect("index");
    let permuted = ModelInput {
        images: window.images.index_select(&index, 0).expect("select"),
        frames: order
            .iter()
            .map(|&i| window.frames[i as usize].clone())
            .collect(),
    };
    let out = model.forward(&window).expect("forward");
    let out_permuted = model.forward(&permuted).expect("forward");
    let reorder = |t: &Tensor| t.index_select(&index, 0).expect("select");
    let expected = Prediction {
        pointmap: reorder(&out.pointmap),
        confidence: reorder(&out.confidence),
        pose_raymap: reorder(&out.pose_raymap),
        rig_raymap: reorder(&out.rig_raymap),
    };
    let diff = prediction_diff(&expected, &out_permuted);
    assert!(diff < 1e-4, "max difference {diff}");
}

#[test]
fn save_load_roundtrip_gives_identical_output() {
    let cfg = tiny();
    let dir = tempfile::tempdir().expect("tempdir");
    let model = Rig3r::new_random(&cfg, 9, &Device::Cpu).expect("model");
    model.save_dir(dir.path()).expect("save");
    let loaded = Rig3r::load_dir(dir.path(), &Device::Cpu).expect("load");
    assert_eq!(loaded.config(), &cfg);
    assert_eq!(loaded.params().len(), model.params().len());
    let window = input(&cfg, 3);
    let diff = prediction_diff(
        &model.forward(&window).expect("forward"),
        &loaded.forward(&window).expect("forward"),
    );
    assert_eq!(diff, 0.0);
    let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE)).expect("read");
    let from_bytes = Rig3r::load_from_bytes(&cfg, bytes, &Device::Cpu).expect("bytes");
    assert_eq!(
        prediction_diff(
            &model.forward(&window).expect("forward"),
            &from_bytes.forward(&window).expect("forward")
        ),
        0.0
    );
}

#[test]
fn loading_with_a_wrong_config_names_the_tensor() {
    let cfg = tiny();
    let dir = tempfile::tempdir().expect("tempdir");
    let weights = dir.path().join(WEIGHTS_FILE);
    Rig3r::new_random(&cfg, 1, &Device::Cpu)
        .expect("model")
        .save(&weights)
        .expect("save");

    // Wrong width: the first tensor fetched has the wrong shape.
    let wider = ModelConfig {
        enc_dim: 40,
        ..cfg.clone()
    };
    let err = Rig3r::load(&wider, &weights, &Device::Cpu).expect_err("shape mismatch");
    let msg = err.to_string();
    assert!(msg.contains("`encoder.patch_embed.weight`"), "{msg}");
    assert!(matches!(err, ModelError::Tensor { .. }));

    // More blocks than the file has: the missing one is named.
    let deeper = ModelConfig {
        dec_depth: 3,
        ..cfg.clone()
    };
    let msg = Rig3r::load(&deeper, &weights, &Device::Cpu)
        .expect_err("missing tensor")
        .to_string();
    assert!(
        msg.contains("`decoder.blocks.2.norm1.weight`") && msg.contains("missing"),
        "{msg}"
    );

    // Fewer blocks than the file has: the unused tensors are reported.
    let shallower = ModelConfig {
        enc_depth: 1,
        ..cfg.clone()
    };
    let msg = Rig3r::load(&shallower, &weights, &Device::Cpu)
        .expect_err("extra tensor")
        .to_string();
    assert!(msg.contains("`encoder.blocks.1."), "{msg}");

    let msg = Rig3r::load(&cfg, &dir.path().join("absent.safetensors"), &Device::Cpu)
        .expect_err("no file")
        .to_string();
    assert!(msg.contains("absent.safetensors"), "{msg}");
}

#[test]
fn absent_metadata_differs_from_present() {
    let cfg = tiny();
    let model = Rig3r::new_random(&cfg, 2, &Device::Cpu).expect("model");
    let window = input(&cfg, 3);
    let base = model.forward(&window).expect("forward");
    let drops: [fn(&mut FrameMetadata); 3] = [
        |f| f.camera_id = None,
        |f| f.time_s = None,
        |f| f.rig_raymap = None,
    ];
    for drop_field in drops {
        let mut dropped = window.clone();
        drop_field(&mut dropped.frames[1]);
        let out = model.forward(&dropped).expect("forward");
        assert!(prediction_diff(&base, &out) > 1e-6);
    }
}

#[test]
fn large_labels_are_accepted() {
    let cfg = tiny();
    let model = Rig3r::new_random(&cfg, 2, &Device::Cpu).expect("model");
    let mut window = input(&cfg, 2);
    window.frames[0].frame_index = usize::MAX;
    window.frames[1].camera_id = Some(1 << 40);
    let out = model.forward(&window).expect("forward");
    for frame in out.to_frames().expect("frames") {
        assert!(frame.pointmap.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn bad_input_is_an_error() {
    let cfg = tiny();
    let model = Rig3r::new_random(&cfg, 2, &Device::Cpu).expect("model");
    let mut window = input(&cfg, 2);
    window.frames.pop();
    assert!(matches!(model.forward(&window), Err(ModelError::Input(_))));
    let mut window = input(&cfg, 2);
    window.frames[1].rig_raymap = Some(vec![0.0; 5]);
    assert!(matches!(model.forward(&window), Err(ModelError::Input(_))));
    let window = ModelInput {
        images: images(&ModelConfig::small(), 1, 0),
        frames: full_metadata(&cfg, 1),
    };
    assert!(matches!(model.forward(&window), Err(ModelError::Input(_))));
}

#[test]
fn differentiable_ops_match_fused_ops() {
    let cfg = tiny();
    let mut model = Rig3r::new_random(&cfg, 4, &Device::Cpu).expect("model");
    let window = input(&cfg, 3);
    let fused = model.forward(&window).expect("forward");
    model.set_ops_mode(OpsMode::Differentiable);
    let plain = model.forward(&window).expect("forward");
    let diff = prediction_diff(&fused, &plain);
    assert!(diff < 1e-4, "max difference {diff}");
}

#[test]
fn param_count_matches_the_built_model() {
    for cfg in [tiny(), ModelConfig::small()] {
        let model = Rig3r::new_random(&cfg, 0, &Device::Cpu).expect("model");
        let built: usize = model.params().values().map(|t| t.elem_count()).sum();
        let counted = Rig3r::param_count(&cfg).expect("count");
        assert_eq!(counted.total, built);
        assert_eq!(
            counted.total,
            counted.encoder
                + counted.metadata
                + counted.decoder
                + counted.point_head
                + counted.raymap_heads
        );
    }
    // The large model is counted without allocating its weights.
    let large = Rig3r::param_count(&ModelConfig::large()).expect("count");
    assert!(large.total > 600_000_000, "{large:?}");
}

#[test]
fn analytic_flops_match_the_run() {
    for (cfg, frames) in [(tiny(), 1), (tiny(), 5), (ModelConfig::small(), 2)] {
        let model = Rig3r::new_random(&cfg, 0, &Device::Cpu).expect("model");
        let window = input(&cfg, frames);
        take_flop_count();
        model.forward(&window).expect("forward");
        assert_eq!(take_flop_count(), flops_per_forward(&cfg, frames).total());
    }
}

#[test]
fn config_json_roundtrip_and_validation() {
    for cfg in [tiny(), ModelConfig::small(), ModelConfig::large()] {
        cfg.validate().expect("valid");
        assert_eq!(ModelConfig::from_json(&cfg.to_json()).expect("json"), cfg);
    }
    let bad = ModelConfig {
        patch_size: 5,
        ..tiny()
    };
    assert!(matches!(bad.validate(), Err(ModelError::Config(_))));
    for eps in [0.0, -1.0, f64::NAN] {
        let bad = ModelConfig {
            layer_norm_eps: eps,
            ..tiny()
        };
        assert!(
            matches!(bad.validate(), Err(ModelError::Config(_))),
            "{eps}"
        );
    }
    assert!(ModelConfig::preset("medium").is_err());
}

#[test]
fn preset_parameter_counts() {
    let small = Rig3r::param_count(&ModelConfig::small()).expect("small");
    let large = Rig3r::param_count(&ModelConfig::large()).expect("large");
    eprintln!("small: {small:?}\nlarge: {large:?}");
    assert!(small.total < 5_000_000);
}

#[test]
fn varmap_copy_builds_the_same_model() {
    let cfg = tiny();
    let model = Rig3r::new_random(&cfg, 6, &Device::Cpu).expect("model");
    let varmap = model.to_varmap().expect("varmap");
    assert_eq!(varmap.all_vars().len(), model.params().len());
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
    let mut trainable = Rig3r::from_var_builder(&cfg, vb).expect("from varmap");
    trainable.set_ops_mode(OpsMode::Differentiable);
    let window = input(&cfg, 2);
    let diff = prediction_diff(
        &model.forward(&window).expect("forward"),
        &trainable.forward(&window).expect("forward"),
    );
    assert!(diff < 1e-4, "max difference {diff}");
}

#[test]
fn bench_reports_rates_and_ratios() {
    // A quick run of the `bench model` machinery (the real figures come
    // from `rig3r bench model` in release).
    let options = BenchOptions {
        small_frames: 2,
        large_frames: None,
        repeats: 3,
        matmul_size: 128,
    };
    let report = bench_forward(&options, &Device::Cpu).expect("bench");
    assert_eq!(report.rows.len(), 1);
    let row = &report.rows[0];
    assert_eq!((row.preset.as_str(), row.frames), ("small", 2));
    assert_eq!(
        row.flops,
        flops_per_forward(&ModelConfig::small(), 2).total()
    );
    assert!(report.matmul_gflops > 0.0 && report.matmul_gflops.is_finite());
    assert!(row.min_s > 0.0 && row.min_s <= row.median_s);
    assert!(row.best_gflops >= row.gflops && row.gflops > 0.0);
    assert!(row.paired_ratio > 0.0 && row.paired_ratio.is_finite());
    let stages = &row.stage_seconds;
    assert!(stages.encoder > 0.0 && stages.decoder > 0.0 && stages.point_head > 0.0);
    let text = report.to_string();
    assert!(
        text.contains("f32 matmul 128x128") && text.contains("per-pass ratios"),
        "{text}"
    );
}

#[test]
fn conv_by_matmul_matches_candle_conv2d_and_its_gradients() {
    use candle_core::Var;
    let device = Device::Cpu;
    for (in_ch, out_ch, k, h, w) in [(3, 5, 3, 7, 6), (4, 2, 1, 5, 5), (2, 3, 5, 6, 9)] {
        let xs =
            Var::from_vec(pattern(2 * in_ch * h * w, k), (2, in_ch, h, w), &device).expect("input");
        let weight = Var::from_vec(
            pattern(out_ch * in_ch * k * k, 3 + k)
                .iter()
                .map(|v| v - 0.5)
                .collect(),
            (out_ch, in_ch, k, k),
            &device,
        )
        .expect("weight");
        let ours =
            super::layers::conv_same_by_matmul(xs.as_tensor(), weight.as_tensor()).expect("ours");
        let candle = xs
            .as_tensor()
            .conv2d(weight.as_tensor(), k / 2, 1, 1, 1)
            .expect("candle");
        assert!(max_abs_diff(&ours, &candle) < 1e-5, "k {k}: outputs differ");
        // A loss that weights every output differently, so a permuted
        // gradient cannot pass.
        let probe =
            Tensor::from_vec(pattern(ours.elem_count(), 11), ours.dims(), &device).expect("probe");
        let our_grads = (ours * &probe)
            .expect("mul")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("backward");
        let candle_grads = (candle * &probe)
            .expect("mul")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("backward");
        for var in [&xs, &weight] {
            let ours = our_grads.get(var.as_tensor()).expect("our gradient");
            let theirs = candle_grads.get(var.as_tensor()).expect("candle gradient");
            assert!(max_abs_diff(ours, theirs) < 1e-4, "k {k}: gradients differ");
            assert!(max_abs_diff(ours, &ours.zeros_like().expect("zeros")) > 0.0);
        }
    }
    let bad = Tensor::zeros((1, 3, 4, 4), candle_core::DType::F32, &device).expect("input");
    let even = Tensor::zeros((2, 3, 2, 2), candle_core::DType::F32, &device).expect("weight");
    assert!(super::layers::conv_same_by_matmul(&bad, &even).is_err());
}
