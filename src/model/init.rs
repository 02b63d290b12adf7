//! VarBuilder backends: seeded random init, shape-only (for parameter
//! counts), and a recorder that keeps every tensor the model fetched (for
//! saving, and for naming the tensor a load failed on).

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::Init;

/// SplitMix64: a tiny seedable generator. candle's CPU random ops use a
/// thread RNG that cannot be seeded, so initial weights are drawn here.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1], never 0 so that `ln` is finite.
    fn next_unit(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }
}

/// FNV-1a of a tensor name: each tensor's stream depends on seed and name
/// only, so adding a tensor does not change the others.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

fn seeded_values(seed: u64, name: &str, len: usize, init: Init, fan_in: usize) -> Vec<f32> {
    let mut rng = SplitMix64(seed ^ name_hash(name));
    let normal = |rng: &mut SplitMix64, mean: f64, stdev: f64, out: &mut Vec<f32>| {
        // Box-Muller, one value per pair of draws (simple, init speed is not critical).
        let r = (-2.0 * rng.next_unit().ln()).sqrt();
        let theta = std::f64::consts::TAU * rng.next_unit();
        out.push((mean + stdev * r * theta.cos()) as f32);
    };
    let mut values = Vec::with_capacity(len);
    match init {
        Init::Const(c) => values.resize(len, c as f32),
        Init::Randn { mean, stdev } => {
            for _ in 0..len {
                normal(&mut rng, mean, stdev, &mut values);
            }
        }
        Init::Uniform { lo, up } => {
            for _ in 0..len {
                values.push((lo + (up - lo) * rng.next_unit()) as f32);
            }
        }
        Init::Kaiming { .. } => {
            // The model only asks for Const/Randn/Uniform; treat Kaiming as He normal.
            let stdev = (2.0 / fan_in.max(1) as f64).sqrt();
            for _ in 0..len {
                normal(&mut rng, 0.0, stdev, &mut values);
            }
        }
    }
    values
}

/// Draws every requested tensor from a seeded generator.
pub(crate) struct SeededInit {
    pub seed: u64,
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let fan_in = s.dims().iter().skip(1).product::<usize>();
        let values = seeded_values(self.seed, name, s.elem_count(), h, fan_in);
        Tensor::from_vec(values, s, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("seeded init cannot create `{name}` without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Returns zero-stride views of one scalar: builds the module tree without
/// allocating its weights, so parameter counts of the large model are free.
pub(crate) struct ShapeOnly;

impl SimpleBackend for ShapeOnly {
    fn get(&self, s: Shape, _: &str, _: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("shape-only backend cannot create `{name}` without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// What a [`Recorder`] saw: every tensor fetched, and the first failure.
#[derive(Default)]
pub(crate) struct Record {
    pub tensors: BTreeMap<String, Tensor>,
    pub first_failure: Option<(String, String)>,
}

/// Wraps a backend and records each fetched tensor by name.
pub(crate) struct Recorder<B> {
    pub inner: B,
    pub record: Arc<Mutex<Record>>,
}

impl<B: SimpleBackend> SimpleBackend for Recorder<B> {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let fetched = self.inner.get(s.clone(), name, h, dtype, dev);
        let mut record = self
            .record
            .lock()
            .map_err(|_| candle_core::Error::Msg("weight recorder lock poisoned".to_string()))?;
        match &fetched {
            Ok(t) => {
                record.tensors.insert(name.to_string(), t.clone());
            }
            Err(e) if record.first_failure.is_none() => {
                // First line only: candle appends a backtrace when RUST_BACKTRACE is set.
                let e = e.to_string();
                let e = e.lines().next().unwrap_or_default();
                let reason = if self.inner.contains_tensor(name) {
                    format!("expected shape {s:?}: {e}")
                } else {
                    format!("missing (expected shape {s:?})")
                };
                record.first_failure = Some((name.to_string(), reason));
            }
            Err(_) => {}
        }
        fetched
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.inner.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}
