//! Per-frame metadata embedding (paper §3.3): frame index, camera id and
//! timestamp as 1D sine-cosine, the rig raymap patch through a linear layer.
//! Each part is `enc_dim / 4` wide; the four are concatenated and added to the
//! frame's patch tokens. Absent camera id, time or rig raymap use a learned
//! null embedding per field.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::config::ModelConfig;
use super::layers::Linear;
use super::transformer::sincos_1d;

/// Metadata of one input frame. Frame index and camera id are labels: any
/// `usize` is accepted (training draws them from a larger range, §3.3).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameMetadata {
    /// Position label of the frame in the window; always present.
    pub frame_index: usize,
    /// Label of the physical camera, shared by its frames.
    pub camera_id: Option<usize>,
    /// Seconds since the window's first timestep.
    pub time_s: Option<f64>,
    /// Rig raymap H×W×6 (`[dx, dy, dz, cx, cy, cz]` per pixel, row-major),
    /// in the rig frame, at the model's input size.
    pub rig_raymap: Option<Vec<f32>>,
}

/// Std of the learned null embeddings at init.
const NULL_INIT_STD: f64 = 0.02;
/// Std of the rig raymap projection at init: 1/sqrt(6 inputs), so a unit
/// ray direction maps to O(1) outputs.
const RIG_PROJ_INIT_STD: f64 = 0.408;

#[derive(Debug, Clone)]
pub struct MetadataEmbedding {
    null_camera: Tensor,
    null_time: Tensor,
    null_rig: Tensor,
    rig_proj: Linear,
    part_dim: usize,
    time_scale: f64,
    patch: usize,
    grid: (usize, usize),
}

/// `values` where `present` is 1, the broadcast null embedding where 0.
/// Written with mul/add so that gradients reach the null parameter.
fn select_or_null(values: &Tensor, present: &Tensor, null: &Tensor) -> Result<Tensor> {
    let absent = (1.0 - present)?;
    let null = null.reshape((1, 1, null.elem_count()))?;
    values
        .broadcast_mul(present)?
        .broadcast_add(&null.broadcast_mul(&absent)?)
}

impl MetadataEmbedding {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let part_dim = cfg.meta_part_dim();
        let null_init = Init::Randn {
            mean: 0.0,
            stdev: NULL_INIT_STD,
        };
        Ok(Self {
            null_camera: vb.get_with_hints(part_dim, "null_camera", null_init)?,
            null_time: vb.get_with_hints(part_dim, "null_time", null_init)?,
            null_rig: vb.get_with_hints(part_dim, "null_rig", null_init)?,
            // Unit-scale outputs like the sine-cosine parts: at the usual 0.02
            // the rig signal started 30x weaker than the others and training
            // took thousands of steps to grow it (measured: rig loss flat).
            rig_proj: Linear::with_std(6, part_dim, RIG_PROJ_INIT_STD, vb.pp("rig_proj"))?,
            part_dim,
            time_scale: cfg.time_embed_scale,
            patch: cfg.patch_size,
            grid: cfg.grid(),
        })
    }

    /// Mean of a frame's H×W×6 raymap over each patch -> P×6 values.
    fn patch_means(&self, raymap: &[f32], out: &mut Vec<f32>) {
        let (rows, cols) = self.grid;
        let p = self.patch;
        let width = cols * p;
        let inv_count = 1.0 / (p * p) as f32;
        for r in 0..rows {
            for c in 0..cols {
                let mut sum = [0f32; 6];
                for y in r * p..(r + 1) * p {
                    let row_start = (y * width + c * p) * 6;
                    for pixel in raymap[row_start..row_start + p * 6].chunks_exact(6) {
                        for (s, v) in sum.iter_mut().zip(pixel) {
                            *s += v;
                        }
                    }
                }
                out.extend(sum.iter().map(|s| s * inv_count));
            }
        }
    }

    /// Embedding (N, P, enc_dim) for the frames. Rig raymap lengths must
    /// have been checked by the caller (H*W*6 each).
    pub fn forward(&self, frames: &[FrameMetadata], device: &Device) -> Result<Tensor> {
        let n = frames.len();
        let d = self.part_dim;
        let (rows, cols) = self.grid;
        let patches = rows * cols;

        let mut index_emb = Vec::with_capacity(n * d);
        let mut camera_emb = Vec::with_capacity(n * d);
        let mut time_emb = Vec::with_capacity(n * d);
        let mut camera_present = Vec::with_capacity(n);
        let mut time_present = Vec::with_capacity(n);
        let mut rig_present = Vec::with_capacity(n);
        let mut rig_patches = Vec::with_capacity(n * patches * 6);
        for frame in frames {
            sincos_1d(frame.frame_index as f64, d, &mut index_emb);
            match frame.camera_id {
                Some(id) => sincos_1d(id as f64, d, &mut camera_emb),
                None => camera_emb.resize(camera_emb.len() + d, 0.0),
            }
            camera_present.push(frame.camera_id.is_some() as u8 as f32);
            match frame.time_s {
                Some(t) => sincos_1d(t * self.time_scale, d, &mut time_emb),
                None => time_emb.resize(time_emb.len() + d, 0.0),
            }
            time_present.push(frame.time_s.is_some() as u8 as f32);
            match &frame.rig_raymap {
                Some(raymap) => self.patch_means(raymap, &mut rig_patches),
                None => rig_patches.resize(rig_patches.len() + patches * 6, 0.0),
            }
            rig_present.push(frame.rig_raymap.is_some() as u8 as f32);
        }

        let per_frame = |values: Vec<f32>| Tensor::from_vec(values, (n, 1, d), device);
        let mask = |values: Vec<f32>| Tensor::from_vec(values, (n, 1, 1), device);
        let index_part = per_frame(index_emb)?;
        let camera_part = select_or_null(
            &per_frame(camera_emb)?,
            &mask(camera_present)?,
            &self.null_camera,
        )?;
        let time_part =
            select_or_null(&per_frame(time_emb)?, &mask(time_present)?, &self.null_time)?;
        let rig_proj =
            self.rig_proj
                .forward(&Tensor::from_vec(rig_patches, (n, patches, 6), device)?)?;
        let rig_part = select_or_null(&rig_proj, &mask(rig_present)?, &self.null_rig)?;

        let spread = |t: Tensor| t.broadcast_as((n, patches, d));
        Tensor::cat(
            &[
                spread(index_part)?,
                spread(camera_part)?,
                spread(time_part)?,
                rig_part,
            ],
            2,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::init::SeededInit;

    #[test]
    fn absent_fields_use_the_learned_null_embeddings() {
        let cfg = ModelConfig {
            image_height: 8,
            image_width: 8,
            patch_size: 4,
            enc_dim: 16,
            ..ModelConfig::small()
        };
        let vb = VarBuilder::from_backend(
            Box::new(SeededInit { seed: 1 }),
            candle_core::DType::F32,
            Device::Cpu,
        );
        let embedding = MetadataEmbedding::new(&cfg, vb).expect("embedding");
        let frames = [
            FrameMetadata {
                frame_index: 0,
                camera_id: Some(0),
                time_s: Some(0.0),
                rig_raymap: Some(vec![0.0; 8 * 8 * 6]),
            },
            FrameMetadata {
                frame_index: 0,
                ..Default::default()
            },
        ];
        let out = embedding.forward(&frames, &Device::Cpu).expect("forward");
        assert_eq!(out.dims(), &[2, 4, 16]);
        let d = cfg.meta_part_dim();
        let part = |frame: usize, which: usize| -> Vec<f32> {
            out.get(frame)
                .and_then(|t| t.get(0))
                .and_then(|t| t.narrow(0, which * d, d))
                .and_then(|t| t.to_vec1())
                .expect("part")
        };
        let null = |t: &Tensor| t.to_vec1::<f32>().expect("null");
        // Frame index is embedded in both; camera, time and rig take the null
        // parameters when absent, which are neither zeros nor the present value.
        assert_eq!(part(0, 0), part(1, 0));
        assert_eq!(part(1, 1), null(&embedding.null_camera));
        assert_eq!(part(1, 2), null(&embedding.null_time));
        assert_eq!(part(1, 3), null(&embedding.null_rig));
        for which in 1..4 {
            assert_ne!(part(0, which), part(1, which));
            assert!(part(1, which).iter().any(|&v| v != 0.0));
        }
    }

    #[test]
    fn patch_means_average_each_patch() {
        let cfg = ModelConfig {
            image_height: 4,
            image_width: 4,
            patch_size: 2,
            enc_dim: 16,
            ..ModelConfig::small()
        };
        let vb = VarBuilder::from_backend(
            Box::new(SeededInit { seed: 1 }),
            candle_core::DType::F32,
            Device::Cpu,
        );
        let embedding = MetadataEmbedding::new(&cfg, vb).expect("embedding");
        // Channel 0 holds the pixel's x coordinate, channel 5 its y.
        let raymap: Vec<f32> = (0..16)
            .flat_map(|i| [(i % 4) as f32, 0.0, 1.0, 0.0, 0.0, (i / 4) as f32])
            .collect();
        let mut means = Vec::new();
        embedding.patch_means(&raymap, &mut means);
        assert_eq!(means.len(), 4 * 6);
        assert_eq!(means[..6], [0.5, 0.0, 1.0, 0.0, 0.0, 0.5]);
        assert_eq!(means[6..12], [2.5, 0.0, 1.0, 0.0, 0.0, 0.5]);
        assert_eq!(means[18..24], [2.5, 0.0, 1.0, 0.0, 0.0, 2.5]);
    }
}
