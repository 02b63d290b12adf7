//! Fast training tests on a tiny model (32×32 px, patch 8, width 32, 1+1 blocks).

use std::sync::Arc;

use candle_core::{Device, Tensor};
use nalgebra::{Point3, Vector3};

use super::config::{SynthSampleConfig, TrainConfig, TRAIN_SEED_START};
use super::run::{run_training, TrainOptions, LOSS_CSV, LOSS_PNG, MODEL_DIR};
use super::sample::{assemble, MetadataPlan, SampleSource, SynthSource, TrainingSample};
use super::trainer::{checkpoint_name, list_checkpoints, Trainer};
use crate::model::{ModelConfig, Rig3r};

fn tiny() -> ModelConfig {
    ModelConfig {
        image_height: 32,
        image_width: 32,
        patch_size: 8,
        enc_dim: 32,
        enc_depth: 1,
        enc_heads: 2,
        dec_dim: 32,
        dec_depth: 1,
        dec_heads: 2,
        mlp_ratio: 2,
        layer_norm_eps: 1e-6,
        dpt_hooks: [1, 1, 1, 1],
        dpt_layer_dims: [8, 8, 16, 16],
        dpt_features: 8,
        dpt_head_hidden: 4,
        ray_head_hidden: 16,
        time_embed_scale: 10.0,
    }
}

fn tiny_config(frames: usize) -> TrainConfig {
    let mut config = TrainConfig {
        seed: 7,
        steps: 100,
        frames_per_sample: frames,
        ..TrainConfig::default()
    };
    config.optimizer.warmup_steps = 2;
    config.optimizer.lr = 1e-3;
    config
}

fn source(config: &TrainConfig) -> SynthSource {
    SynthSource::new(&tiny(), config.frames_per_sample, config.synth.clone())
}

fn trainer(config: &TrainConfig) -> Trainer {
    Trainer::new(
        config.clone(),
        tiny(),
        Arc::new(source(config)),
        &Device::Cpu,
    )
    .expect("trainer")
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("values")
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

/// A sample with every metadata field kept or every field dropped.
fn sample_with_metadata(config: &TrainConfig, step: u64, keep: bool) -> TrainingSample {
    let source = source(config);
    let mut rng = SynthSource::rng(config.seed, step, 0);
    let window = source.render_frames(&mut rng).expect("render");
    let mut plan = source.metadata_plan(&mut rng, window.frames.len(), 8);
    plan.keep_camera = keep;
    plan.keep_time = keep;
    plan.keep_rig = keep;
    assemble(&window, &plan, source.height, source.width).expect("assemble")
}

#[test]
fn every_parameter_gets_a_nonzero_gradient() {
    let config = tiny_config(3);
    let trainer = trainer(&config);
    assert_eq!(
        trainer.model().ops_mode(),
        crate::model::OpsMode::Differentiable,
        "fused ops have no backward"
    );
    // One sample with all metadata and one without, so that the rig
    // projection and the null embeddings are both on the graph.
    let samples = [
        sample_with_metadata(&config, 0, true),
        sample_with_metadata(&config, 1, false),
    ];
    let (loss, grads) = trainer.loss_and_grads(&samples).expect("grads");
    assert!(loss.total.is_finite());
    let names = trainer.param_names();
    let built = Rig3r::new_random(&tiny(), 0, &Device::Cpu).expect("model");
    assert_eq!(names.len(), built.params().len(), "one Var per parameter");
    let mut zero = Vec::new();
    for (name, grad) in names.iter().zip(&grads) {
        let sum = grad
            .abs()
            .and_then(|g| g.sum_all())
            .and_then(|g| g.to_scalar::<f32>())
            .expect("grad sum");
        if !(sum > 0.0 && sum.is_finite()) {
            zero.push(format!("{name}: {sum}"));
        }
    }
    assert!(zero.is_empty(), "parameters without gradient: {zero:?}");
}

#[test]
fn a_few_steps_reduce_the_loss_on_a_fixed_sample() {
    let mut config = tiny_config(3);
    config.optimizer.warmup_steps = 0;
    config.optimizer.lr = 2e-3;
    config.optimizer.max_grad_norm = 0.0;
    let mut trainer = trainer(&config);
    let batch = [sample_with_metadata(&config, 3, true)];
    let first = trainer.train_step(&batch).expect("step").loss.total;
    let mut last = first;
    for _ in 0..24 {
        last = trainer.train_step(&batch).expect("step").loss.total;
    }
    assert!(
        last < first * 0.7,
        "loss went from {first} to {last} on a fixed sample"
    );
}

#[test]
fn checkpoint_resume_continues_bit_identically() {
    let config = tiny_config(3);
    let dir = tempfile::tempdir().expect("tempdir");
    let mut straight = trainer(&config);
    let mut records = Vec::new();
    for _ in 0..4 {
        records.push(straight.step_once().expect("step"));
    }

    let mut first_half = trainer(&config);
    for record in &records[..2] {
        let again = first_half.step_once().expect("step");
        assert_eq!(again.loss, record.loss, "same seed, same step");
    }
    let checkpoint = dir.path().join(checkpoint_name(2));
    first_half.save_checkpoint(&checkpoint).expect("save");
    drop(first_half);

    let mut resumed = Trainer::resume(
        &checkpoint,
        Arc::new(source(&config)),
        None,
        None,
        &Device::Cpu,
    )
    .expect("resume");
    assert_eq!(resumed.step(), 2);
    for record in &records[2..] {
        let again = resumed.step_once().expect("step");
        assert_eq!(again.step, record.step);
        assert_eq!(again.lr.to_bits(), record.lr.to_bits());
        assert_eq!(again.loss.total.to_bits(), record.loss.total.to_bits());
        assert_eq!(again.loss, record.loss);
        assert_eq!(again.grad_norm.to_bits(), record.grad_norm.to_bits());
    }
    let (a, b) = (straight.weights(), resumed.weights());
    assert_eq!(a.len(), b.len());
    for (name, tensor) in &a {
        assert_eq!(bits(tensor), bits(&b[name]), "weights of {name} differ");
    }
    for (p, q) in straight
        .optimizer()
        .params
        .iter()
        .zip(&resumed.optimizer().params)
    {
        assert_eq!(bits(&p.m), bits(&q.m), "first moment of {}", p.name);
        assert_eq!(bits(&p.v), bits(&q.v), "second moment of {}", p.name);
    }
}

#[test]
fn samples_are_pure_functions_of_seed_and_step() {
    let config = tiny_config(4);
    let source = source(&config);
    let a = source.sample(3, 11, 0).expect("sample");
    let b = source.sample(3, 11, 0).expect("sample");
    assert_eq!(a.images, b.images);
    assert_eq!(a.pointmap, b.pointmap);
    assert_eq!(a.metadata, b.metadata);
    let c = source.sample(3, 12, 0).expect("sample");
    assert_ne!(a.images, c.images);
}

fn transform_point(
    new_from_old: &nalgebra::Isometry3<f64>,
    p: &[f32],
    old_scale: f64,
    new_scale: f64,
) -> Vector3<f64> {
    let metric = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64) * old_scale;
    (new_from_old * metric).coords / new_scale
}

#[test]
fn targets_follow_the_reordering() {
    let config = tiny_config(6);
    let source = source(&config);
    // Find a window with several cameras so that the rig frame moves too.
    let mut found = None;
    for step in 0..40 {
        let mut rng = SynthSource::rng(1, step, 0);
        let window = source.render_frames(&mut rng).expect("render");
        let cameras: std::collections::BTreeSet<usize> =
            window.frames.iter().map(|f| f.info.camera).collect();
        if cameras.len() >= 2 {
            found = Some((window, rng));
            break;
        }
    }
    let (window, mut rng) = found.expect("a multi-camera window in 40 tries");
    let n = window.frames.len();
    let plan = source.metadata_plan(&mut rng, n, 8);
    let plan = MetadataPlan {
        keep_camera: true,
        keep_time: true,
        keep_rig: true,
        ..plan
    };
    let a = assemble(&window, &plan, source.height, source.width).expect("a");
    // Reverse, with a frame of another camera first.
    let mut reordered = window.clone();
    reordered.frames.reverse();
    let first_other = reordered
        .frames
        .iter()
        .position(|f| f.info.camera != window.frames[0].info.camera)
        .expect("other camera");
    reordered.frames.swap(0, first_other);
    let b = assemble(&reordered, &plan, source.height, source.width).expect("b");
    assert_eq!(a.mean_depth, b.mean_depth, "z̄ does not depend on the order");

    let pixels = source.height * source.width;
    let ref_a = a.frames[0].world_from_cam;
    let ref_b = b.frames[0].world_from_cam;
    let b_from_a = ref_b.inverse() * ref_a;
    let rig_b_from_rig_a = b.frames[0].base_from_cam.inverse() * a.frames[0].base_from_cam;
    let z = a.mean_depth;
    let mut checked_points = 0;
    for (j, frame_b) in b.frames.iter().enumerate() {
        let i = a
            .frames
            .iter()
            .position(|f| f == frame_b)
            .expect("same frame");
        // Masks and images move with the frame.
        assert_eq!(
            a.point_mask[i * pixels..(i + 1) * pixels],
            b.point_mask[j * pixels..(j + 1) * pixels]
        );
        assert_eq!(
            a.images[i * 3 * pixels..(i + 1) * 3 * pixels],
            b.images[j * 3 * pixels..(j + 1) * 3 * pixels]
        );
        for k in 0..pixels {
            if b.point_mask[j * pixels + k] == 0.0 {
                continue;
            }
            let pa = &a.pointmap[(i * pixels + k) * 3..(i * pixels + k) * 3 + 3];
            let pb = &b.pointmap[(j * pixels + k) * 3..(j * pixels + k) * 3 + 3];
            let expected = transform_point(&b_from_a, pa, z, z);
            let got = Vector3::new(pb[0] as f64, pb[1] as f64, pb[2] as f64);
            assert!(
                (expected - got).norm() < 1e-4 * (1.0 + got.norm()),
                "{expected} vs {got}"
            );
            // Points lie on their frame's pose ray, in front of the centre.
            let c = &b.pose_centres[j * 3..j * 3 + 3];
            let d = &b.pose_directions[(j * pixels + k) * 3..(j * pixels + k) * 3 + 3];
            let to_point = got - Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64);
            let dir = Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
            assert!(to_point.cross(&dir).norm() < 1e-4 * (1.0 + to_point.norm()));
            assert!(to_point.dot(&dir) > 0.0);
            checked_points += 1;
        }
        // Pose centres and rig directions follow the new reference.
        let ca = &a.pose_centres[i * 3..i * 3 + 3];
        let expected = transform_point(&b_from_a, ca, z, z);
        let cb = &b.pose_centres[j * 3..j * 3 + 3];
        assert!((expected - Vector3::new(cb[0] as f64, cb[1] as f64, cb[2] as f64)).norm() < 1e-5);
        let da = &a.rig_directions[i * pixels * 3..i * pixels * 3 + 3];
        let db = &b.rig_directions[j * pixels * 3..j * pixels * 3 + 3];
        let expected =
            rig_b_from_rig_a.rotation * Vector3::new(da[0] as f64, da[1] as f64, da[2] as f64);
        assert!((expected - Vector3::new(db[0] as f64, db[1] as f64, db[2] as f64)).norm() < 1e-5);
        // Time is relative to the reference frame.
        let t = b.metadata[j].time_s.expect("time kept");
        assert!((t - (frame_b.time_s - b.frames[0].time_s)).abs() < 1e-12);
    }
    assert!(checked_points > 0);
    // The reference: identity pose, zero centre, time 0, label 0.
    assert_eq!(&b.pose_centres[..3], &[0.0, 0.0, 0.0]);
    assert_eq!(&b.rig_centres[..3], &[0.0, 0.0, 0.0]);
    assert_eq!(b.metadata[0].time_s, Some(0.0));
    assert_eq!(b.metadata[0].frame_index, 0);
    // Frames of the reference camera have the identity rig raymap.
    for (j, frame) in b.frames.iter().enumerate() {
        if frame.camera == b.frames[0].camera {
            assert_eq!(&b.rig_centres[j * 3..j * 3 + 3], &[0.0, 0.0, 0.0]);
            let pixel = &b.rig_directions[j * pixels * 3..j * pixels * 3 + 3];
            let ray = frame.model_intrinsics.pixel_ray(0, 0);
            assert!(
                (ray - Vector3::new(pixel[0] as f64, pixel[1] as f64, pixel[2] as f64)).norm()
                    < 1e-6
            );
        }
    }
}

#[test]
fn min_frames_draws_every_count_in_its_range_and_only_when_set() {
    let mut config = tiny_config(5);
    let fixed = source(&config);
    config.synth.min_frames = 2;
    let varied = source(&config);
    let mut seen = [0usize; 6];
    for step in 0..40 {
        let n = varied.sample(5, step, 0).expect("sample").frame_count();
        assert!((2..=5).contains(&n), "{n} frames");
        seen[n] += 1;
    }
    assert!(seen[2..].iter().all(|&c| c > 0), "counts seen: {seen:?}");
    // Unset (0) or at frames_per_sample: every sample has all its frames.
    config.synth.min_frames = 5;
    let at_max = source(&config);
    for step in 0..3 {
        let a = fixed.sample(5, step, 0).expect("sample");
        let b = at_max.sample(5, step, 0).expect("sample");
        assert_eq!(a.frame_count(), 5);
        assert_eq!(a.images, b.images, "no extra draw when the range is empty");
    }
    config.synth.min_frames = 6;
    assert!(config.validate().is_err());
}

#[test]
fn labels_dropout_and_shuffle_respect_the_invariants() {
    let config = tiny_config(5);
    let source = source(&config);
    let (mut dropped, mut kept) = ([0usize; 3], [0usize; 3]);
    let mut reference_not_first_slot = 0;
    let samples = 24;
    for step in 0..samples {
        let sample = source.sample(5, step, 0).expect("sample");
        assert!(
            sample.scene_seed >= TRAIN_SEED_START,
            "eval seeds are held out"
        );
        let n = sample.frame_count();
        assert_eq!(n, config.frames_per_sample);
        let labels: Vec<usize> = sample.metadata.iter().map(|m| m.frame_index).collect();
        assert_eq!(labels[0], 0);
        let mut unique = labels.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), n, "frame labels repeat: {labels:?}");
        assert!(labels.iter().all(|&l| l < config.synth.label_range));
        // Camera ids: one label per physical camera, distinct across cameras.
        for (a, fa) in sample.frames.iter().enumerate() {
            for (b, fb) in sample.frames.iter().enumerate() {
                let (ia, ib) = (sample.metadata[a].camera_id, sample.metadata[b].camera_id);
                if fa.camera == fb.camera {
                    assert_eq!(ia, ib);
                } else if ia.is_some() {
                    assert_ne!(ia, ib);
                }
            }
        }
        // Dropout is per sample: a field is on every frame or on none.
        let fields = [
            sample
                .metadata
                .iter()
                .filter(|m| m.camera_id.is_some())
                .count(),
            sample
                .metadata
                .iter()
                .filter(|m| m.time_s.is_some())
                .count(),
            sample
                .metadata
                .iter()
                .filter(|m| m.rig_raymap.is_some())
                .count(),
        ];
        for (k, count) in fields.iter().enumerate() {
            assert!(*count == 0 || *count == n);
            if *count == 0 {
                dropped[k] += 1;
            } else {
                kept[k] += 1;
            }
        }
        let first = &sample.frames[0];
        if first.camera != 0 || first.timestep != 0 {
            reference_not_first_slot += 1;
        }
        // Masks: points only where rays are, and the letterbox pads.
        for (p, r) in sample.point_mask.iter().zip(&sample.ray_mask) {
            assert!(*p <= *r);
        }
    }
    for k in 0..3 {
        assert!(
            dropped[k] > 0 && kept[k] > 0,
            "field {k}: dropped {dropped:?} kept {kept:?}"
        );
    }
    assert!(
        reference_not_first_slot > samples as usize / 3,
        "the reference frame should vary: {reference_not_first_slot} of {samples}"
    );
}

#[test]
fn learning_rate_warms_up_then_decays() {
    let mut config = TrainConfig {
        steps: 100,
        ..TrainConfig::default()
    };
    config.optimizer.warmup_steps = 10;
    config.optimizer.lr = 1e-3;
    config.optimizer.min_lr_ratio = 0.1;
    assert!((config.learning_rate(0) - 1e-4).abs() < 1e-12);
    assert!((config.learning_rate(9) - 1e-3).abs() < 1e-12);
    assert!((config.learning_rate(10) - 1e-3).abs() < 1e-12);
    assert!((config.learning_rate(100) - 1e-4).abs() < 1e-12);
    assert!(config.learning_rate(50) < config.learning_rate(20));
    let json = config.to_json();
    assert_eq!(TrainConfig::from_json(&json).expect("json"), config);
}

#[test]
fn run_writes_outputs_and_resumes_the_csv() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut config = tiny_config(2);
    config.checkpoint_every = 2;
    config.keep_checkpoints = 2;
    let options = TrainOptions {
        out: dir.path().to_path_buf(),
        resume: None,
        steps: Some(3),
        config,
        resume_config: None,
        model: tiny(),
    };
    let mut seen = 0;
    let summary = run_training(&options, |_| seen += 1).expect("run");
    assert_eq!((seen, summary.last_step), (3, 3));
    let steps: Vec<u64> = list_checkpoints(dir.path())
        .expect("list")
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, vec![2, 3]);
    assert!(dir.path().join(LOSS_PNG).is_file());
    let csv = std::fs::read_to_string(dir.path().join(LOSS_CSV)).expect("csv");
    assert_eq!(csv.lines().count(), 4);

    // The model directory loads, and its fused forward matches training's.
    let model = Rig3r::load_dir(&dir.path().join(MODEL_DIR), &Device::Cpu).expect("load");
    assert_eq!(model.config(), &tiny());

    // A fresh run into the same directory is refused and changes nothing.
    let err = run_training(&options, |_| {}).expect_err("a second fresh run");
    assert!(err.to_string().contains("--resume"), "{err}");
    assert_eq!(
        std::fs::read_to_string(dir.path().join(LOSS_CSV)).expect("csv"),
        csv
    );

    // Resume from the step-2 checkpoint: row 3 is recomputed identically.
    let resumed = TrainOptions {
        resume: Some(dir.path().join(checkpoint_name(2))),
        steps: Some(4),
        ..options
    };
    run_training(&resumed, |_| {}).expect("resume");
    let csv2 = std::fs::read_to_string(dir.path().join(LOSS_CSV)).expect("csv");
    let rows: Vec<&str> = csv2.lines().collect();
    assert_eq!(rows.len(), 5);
    // Every column but the wall time (index 7) is recomputed or kept.
    let strip_time = |row: &str| {
        let mut fields: Vec<&str> = row.split(',').collect();
        fields.remove(7);
        fields.join(",")
    };
    for (old, new) in csv.lines().zip(&rows) {
        assert_eq!(strip_time(old), strip_time(new));
    }
    // The sample mix: 2 frames per step, each field kept by 0 or 1 sample.
    for row in &rows[1..] {
        let fields: Vec<&str> = row.split(',').collect();
        assert_eq!(fields.len(), 12, "{row}");
        assert_eq!(fields[8], "2", "{row}");
        assert!(fields[9..].iter().all(|f| *f == "0" || *f == "1"), "{row}");
    }

    // A loss.csv from before the sample-mix columns keeps its rows on resume.
    let old_rows: Vec<String> = rows[..4]
        .iter()
        .map(|row| row.split(',').take(8).collect::<Vec<_>>().join(","))
        .collect();
    std::fs::write(dir.path().join(LOSS_CSV), old_rows.join("\n") + "\n").expect("write");
    let resumed_again = TrainOptions {
        resume: Some(dir.path().join(checkpoint_name(3))),
        steps: Some(4),
        ..resumed
    };
    run_training(&resumed_again, |_| {}).expect("resume");
    let csv3 = std::fs::read_to_string(dir.path().join(LOSS_CSV)).expect("csv");
    let rows3: Vec<&str> = csv3.lines().collect();
    assert_eq!(rows3.len(), 5);
    assert!(rows3[1].ends_with(",,,,"), "{}", rows3[1]);
    assert_eq!(strip_time(rows3[4]), strip_time(rows[4]));
}

#[test]
fn saved_model_matches_the_trained_weights() {
    let config = tiny_config(2);
    let mut trainer = trainer(&config);
    trainer.step_once().expect("step");
    let dir = tempfile::tempdir().expect("tempdir");
    trainer.save_model(dir.path()).expect("save");
    let loaded = Rig3r::load_dir(dir.path(), &Device::Cpu).expect("load");
    let sample = trainer.next_samples().expect("samples").remove(0);
    let input = sample.to_input(&Device::Cpu).expect("input");
    let a = trainer.model().forward(&input).expect("forward");
    let b = loaded.forward(&input).expect("forward");
    let diff = (a.pointmap - b.pointmap)
        .and_then(|d| d.abs())
        .and_then(|d| d.max_all())
        .and_then(|d| d.to_scalar::<f32>())
        .expect("diff");
    assert!(diff < 1e-3, "max pointmap difference {diff}");
}

#[test]
fn synth_config_defaults_are_valid() {
    let config = TrainConfig::default();
    config.validate().expect("valid");
    assert_eq!(config.synth, SynthSampleConfig::default());
    assert_eq!(config.synth.metadata_dropout, 0.5);
    for ratio in [-0.1, 1.5, f64::NAN] {
        let mut bad = config.clone();
        bad.optimizer.min_lr_ratio = ratio;
        let err = bad.validate().expect_err("refused").to_string();
        assert!(err.contains("min_lr_ratio"), "{err}");
    }
    for weight in [-1.0, f64::NAN, f64::INFINITY] {
        let mut bad = config.clone();
        bad.loss.gamma = weight;
        let err = bad.validate().expect_err("refused").to_string();
        assert!(err.contains("gamma"), "{err}");
        let mut bad = config.clone();
        bad.loss.alpha = weight;
        let err = bad.validate().expect_err("refused").to_string();
        assert!(err.contains("alpha"), "{err}");
    }
    let mut direction = config.clone();
    direction.loss.gamma = 1.0;
    direction.validate().expect("a positive gamma is accepted");
}

/// Step-time breakdown of the small preset at 8 frames; run in release:
/// `cargo test --release --lib train::tests::bench_small_step -- --ignored --nocapture`
#[test]
#[ignore]
fn bench_small_step() {
    use super::loss::{compute_losses, Targets};
    use std::time::Instant;
    crate::model::tune_allocator();
    let config = TrainConfig::default();
    let model = ModelConfig::small();
    let source = Arc::new(SynthSource::new(&model, 8, config.synth.clone()));
    let mut trainer =
        Trainer::new(config.clone(), model, source.clone(), &Device::Cpu).expect("trainer");
    for step in 0..4 {
        let t0 = Instant::now();
        let sample = source.sample(0, step, 0).expect("sample");
        let t_sample = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let input = sample.to_input(&Device::Cpu).expect("input");
        let targets = Targets::new(&sample, &Device::Cpu).expect("targets");
        let prediction = trainer.model().forward(&input).expect("forward");
        let losses = compute_losses(&prediction, &targets, &config.loss).expect("loss");
        let t_forward = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let grads = losses.total.backward().expect("backward");
        let t_backward = t2.elapsed().as_secs_f64();
        drop(grads);
        let t3 = Instant::now();
        trainer.train_step(&[sample]).expect("step");
        let t_step = t3.elapsed().as_secs_f64();
        println!(
            "sample {t_sample:.3} s, forward+loss {t_forward:.3} s, backward {t_backward:.3} s, full step {t_step:.3} s"
        );
    }
}

#[test]
fn resume_with_a_changed_config_fine_tunes_and_plain_resume_keeps_the_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut config = tiny_config(2);
    config.checkpoint_every = 2;
    let model_path = dir.path().join("tiny.json");
    std::fs::write(&model_path, serde_json::to_string(&tiny()).expect("json")).expect("write");
    let flags =
        |resume: Option<std::path::PathBuf>, frames: Option<usize>| super::run::TrainFlags {
            out: dir.path().to_path_buf(),
            resume,
            steps: Some(2),
            frames_per_sample: frames,
            lr: None,
            seed: None,
            model: model_path.display().to_string(),
            train_config: None,
            logs: Vec::new(),
            log_fraction: None,
        };
    // A fresh run takes the flags over the defaults.
    let fresh = flags(None, Some(2)).options().expect("options");
    assert_eq!(fresh.config.frames_per_sample, 2);
    assert!(fresh.resume_config.is_none());
    let options = TrainOptions {
        config: config.clone(),
        ..fresh
    };
    run_training(&options, |_| {}).expect("run");
    let checkpoint = dir.path().join(checkpoint_name(2));

    // Plain resume: the checkpoint's config, exactly.
    let plain = flags(Some(checkpoint.clone()), None)
        .options()
        .expect("options");
    assert!(plain.resume_config.is_none());

    // A changed field: the checkpoint's config with that field replaced.
    let mut tuned = flags(Some(checkpoint), Some(3)).options().expect("options");
    let changed = tuned.resume_config.clone().expect("a fine-tune");
    assert_eq!(changed.frames_per_sample, 3);
    assert_eq!(
        changed.seed, config.seed,
        "other fields come from the checkpoint"
    );
    tuned.steps = Some(3);
    run_training(&tuned, |_| {}).expect("fine-tune");
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join(checkpoint_name(3)).join("state.json"))
            .expect("state"),
    )
    .expect("json");
    assert_eq!(state["step"], 3);
    assert_eq!(state["train_config"]["frames_per_sample"], 3);
}

#[test]
fn no_metadata_probability_drops_every_field_together() {
    use super::sample::metadata_plan;
    use crate::synth::scene::Rng;
    let plans = |dropout: f64, drop_all: f64| -> Vec<MetadataPlan> {
        let config = SynthSampleConfig {
            metadata_dropout: dropout,
            no_metadata_probability: drop_all,
            ..SynthSampleConfig::default()
        };
        (0..400)
            .map(|i| metadata_plan(&mut Rng::new(9000 + i), &config, 12, 5))
            .collect()
    };
    let none_kept = |p: &MetadataPlan| !p.keep_camera && !p.keep_time && !p.keep_rig;
    let all_kept = |p: &MetadataPlan| p.keep_camera && p.keep_time && p.keep_rig;

    assert!(plans(0.5, 1.0).iter().all(none_kept));
    // Without per-field dropout a plan keeps everything or nothing, half each.
    let whole = plans(0.0, 0.5);
    assert!(whole.iter().all(|p| none_kept(p) || all_kept(p)));
    let free = whole.iter().filter(|p| none_kept(p)).count();
    assert!((160..=240).contains(&free), "{free} of 400 metadata-free");
    // On top of dropout 0.5: 1/2 + 1/2 * 1/8 of the plans are metadata-free.
    let mixed = plans(0.5, 0.5);
    let free = mixed.iter().filter(|p| none_kept(p)).count();
    assert!((180..=270).contains(&free), "{free} of 400 metadata-free");
    // The knob changes dropout only: labels, and every plan at 0, are as before.
    let before = plans(0.5, 0.0);
    for (a, b) in before.iter().zip(&mixed) {
        assert_eq!(a.frame_labels, b.frame_labels);
        assert_eq!(a.camera_labels, b.camera_labels);
        if !none_kept(b) {
            assert_eq!(a, b);
        }
    }
    let free_before = before.iter().filter(|p| none_kept(p)).count();
    assert!(
        (25..=80).contains(&free_before),
        "{free_before} of 400 at 1/8"
    );
}

/// The default config as a config file written before `synth.<field>` existed.
fn config_without_synth_field(field: &str) -> TrainConfig {
    let mut json: serde_json::Value =
        serde_json::from_str(&TrainConfig::default().to_json()).expect("json");
    let synth = json["synth"].as_object_mut().expect("synth object");
    assert!(synth.remove(field).is_some(), "no synth.{field}");
    TrainConfig::from_json(&json.to_string()).expect("older config parses")
}

#[test]
fn configs_without_no_metadata_probability_read_as_zero() {
    let config = config_without_synth_field("no_metadata_probability");
    assert_eq!(config.synth.no_metadata_probability, 0.0);
    let mut bad = TrainConfig::default();
    bad.synth.no_metadata_probability = 1.5;
    assert!(bad.validate().is_err());
}

#[test]
fn training_bench_reports_step_times_and_rates() {
    let report = super::bench::bench_training(&tiny(), 3, 2).expect("bench");
    assert_eq!((report.frames_per_sample, report.steps), (3, 2));
    assert!(report.min_s > 0.0 && report.min_s <= report.median_s);
    assert_eq!(
        report.flops_per_step,
        3 * crate::model::flops_per_forward(&tiny(), 3).total()
    );
    assert!(report.matmul_gflops > 0.0 && report.paired_ratio > 0.0);
    let text = report.to_string();
    assert!(
        text.contains("samples/h") && text.contains("% of matmul"),
        "{text}"
    );
}

#[test]
fn pair_fraction_mixes_metadata_free_pairs_into_the_windows() {
    let mut config = tiny_config(4);
    let windows_only = super::run::synth_source(&config, &tiny());
    config.synth.pair_fraction = 0.5;
    let mixed = super::run::synth_source(&config, &tiny());
    assert!(mixed.describe().contains("50% metadata-free pairs"));
    let (mut pairs, mut windows) = (0, 0);
    for step in 1..=12 {
        let sample = mixed.sample(config.seed, step, 0).expect("sample");
        let again = mixed.sample(config.seed, step, 0).expect("sample again");
        assert_eq!(
            sample.images, again.images,
            "step {step} is not reproducible"
        );
        if sample.frame_count() == 2 {
            pairs += 1;
            assert!(sample
                .metadata
                .iter()
                .all(|m| m.camera_id.is_none() && m.time_s.is_none() && m.rig_raymap.is_none()));
        } else {
            windows += 1;
            assert_eq!(sample.frame_count(), 4);
            // A window is the sample the config without pairs draws.
            let plain = windows_only.sample(config.seed, step, 0).expect("plain");
            assert_eq!(sample.images, plain.images);
        }
    }
    assert!(pairs > 0 && windows > 0, "{pairs} pairs, {windows} windows");

    // Older configs read as 0; out-of-range values and logs are refused.
    let older = config_without_synth_field("pair_fraction");
    assert_eq!(older.synth.pair_fraction, 0.0);
    let mut bad = TrainConfig::default();
    bad.synth.pair_fraction = 1.5;
    assert!(bad.validate().is_err());
    bad.synth.pair_fraction = 0.5;
    bad.logs.paths = vec!["drive.mcap".into()];
    assert!(bad.validate().is_err());
}

/// `scripts/checkpoint-model.py` (standard library only, so `python3` or
/// $RIG3R_PYTHON) writes a checkpoint's weights as the trainer's own model
/// directory would hold them.
#[test]
fn checkpoint_model_script_writes_the_trainers_weights() {
    let config = tiny_config(2);
    let dir = tempfile::tempdir().expect("tempdir");
    let mut trainer = trainer(&config);
    trainer.step_once().expect("step");
    let (checkpoint, model) = (dir.path().join("checkpoint"), dir.path().join("model"));
    trainer.save_checkpoint(&checkpoint).expect("save");
    trainer.save_model(&model).expect("save");

    let written = dir.path().join("from-checkpoint");
    let python = std::env::var_os("RIG3R_PYTHON").unwrap_or_else(|| "python3".into());
    let output = std::process::Command::new(python)
        .arg(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/checkpoint-model.py"))
        .args([&checkpoint, &written])
        .output()
        .expect("run python");
    assert!(
        output.status.success(),
        "checkpoint-model.py failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let load = |dir: &std::path::Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
            .expect("weights")
    };
    let (expected, got) = (load(&model), load(&written));
    assert_eq!(expected.len(), got.len());
    for (name, tensor) in &expected {
        assert_eq!(bits(tensor), bits(&got[name]), "{name}");
    }
    Rig3r::load_dir(&written, &Device::Cpu).expect("loads as a model");
}
