//! Test helpers: a small deterministic Gaussian sampler (no `rand`
//! dependency) and noise for raymaps.

use nalgebra::Vector3;

use super::Raymap;

/// SplitMix64 stream with Box-Muller normals; deterministic per seed.
pub(crate) struct GaussianNoise {
    state: u64,
}

impl GaussianNoise {
    pub(crate) fn new(seed: u64) -> Self {
        GaussianNoise {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1).
    pub(crate) fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub(crate) fn normal(&mut self) -> f64 {
        let radius = (-2.0 * self.uniform().ln()).sqrt();
        radius * (2.0 * std::f64::consts::PI * self.uniform()).cos()
    }

    pub(crate) fn normal_vector(&mut self) -> Vector3<f64> {
        Vector3::new(self.normal(), self.normal(), self.normal())
    }
}

/// Adds isotropic Gaussian noise of standard deviation `sigma` to every
/// direction and renormalizes. The same seed gives the same underlying draws
/// at every sigma, so errors can be compared across noise levels.
pub(crate) fn noisy_raymap(raymap: &Raymap, sigma: f64, seed: u64) -> Raymap {
    let mut noise = GaussianNoise::new(seed);
    let data = raymap
        .data
        .iter()
        .map(|p| {
            let direction =
                (Vector3::new(p[0], p[1], p[2]) + sigma * noise.normal_vector()).normalize();
            [direction.x, direction.y, direction.z, p[3], p[4], p[5]]
        })
        .collect();
    Raymap {
        width: raymap.width,
        height: raymap.height,
        data,
    }
}
