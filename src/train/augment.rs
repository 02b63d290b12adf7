//! Per-frame photometric augmentation (paper §3.4): colour jitter and
//! Gaussian blur, applied to the source image before letterboxing so that the
//! padding stays exactly zero.

use image::RgbImage;

use crate::synth::scene::Rng;

/// Jitters brightness, contrast, saturation and per-channel gain, then blurs
/// with probability 0.3. Every draw comes from `rng`, so the result is a
/// pure function of the image and the generator state.
pub fn augment_image(image: &mut RgbImage, rng: &mut Rng) {
    let brightness = rng.range(-0.08, 0.08) as f32;
    let contrast = rng.range(0.8, 1.2) as f32;
    let saturation = rng.range(0.7, 1.3) as f32;
    let gains = [
        rng.range(0.94, 1.06) as f32,
        rng.range(0.94, 1.06) as f32,
        rng.range(0.94, 1.06) as f32,
    ];
    let blur_sigma = if rng.chance(0.3) {
        Some(rng.range(0.3, 1.2))
    } else {
        None
    };

    let (width, height) = (image.width() as usize, image.height() as usize);
    let mut plane: Vec<f32> = image.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    let mean = plane.iter().sum::<f32>() / plane.len().max(1) as f32;
    for pixel in plane.chunks_exact_mut(3) {
        let gray = 0.299 * pixel[0] + 0.587 * pixel[1] + 0.114 * pixel[2];
        for (c, value) in pixel.iter_mut().enumerate() {
            let saturated = gray + (*value - gray) * saturation;
            let contrasted = mean + (saturated - mean) * contrast;
            *value = contrasted * gains[c] + brightness;
        }
    }
    if let Some(sigma) = blur_sigma {
        plane = gaussian_blur(&plane, width, height, sigma);
    }
    for (out, value) in image.iter_mut().zip(&plane) {
        *out = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
    }
}

/// Separable Gaussian blur of an interleaved RGB plane, edges clamped.
fn gaussian_blur(plane: &[f32], width: usize, height: usize, sigma: f64) -> Vec<f32> {
    let radius = (2.0 * sigma).ceil() as isize;
    let mut kernel: Vec<f32> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|w| *w /= total);
    let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    let mut horizontal = vec![0f32; plane.len()];
    for y in 0..height {
        for x in 0..width {
            for c in 0..3 {
                let mut sum = 0.0;
                for (k, w) in kernel.iter().enumerate() {
                    let sx = clamp(x as isize + k as isize - radius, width);
                    sum += w * plane[(y * width + sx) * 3 + c];
                }
                horizontal[(y * width + x) * 3 + c] = sum;
            }
        }
    }
    let mut out = vec![0f32; plane.len()];
    for y in 0..height {
        for x in 0..width {
            for c in 0..3 {
                let mut sum = 0.0;
                for (k, w) in kernel.iter().enumerate() {
                    let sy = clamp(y as isize + k as isize - radius, height);
                    sum += w * horizontal[(sy * width + x) * 3 + c];
                }
                out[(y * width + x) * 3 + c] = sum;
            }
        }
    }
    out
}
