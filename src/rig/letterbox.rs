//! Letterboxing a camera image to the model's input size: scale uniformly to
//! fit, centre, pad with zeros.
//!
//! The resampler is our own separable filter (area averaging of the
//! bilinear reconstruction, see `axis_taps`) so that the image is sampled at
//! exactly the points the [`Letterbox`] map names:
//! `x_model = x_src * scale + offset_x` in continuous pixel coordinates where
//! pixel `u` has its centre at `u + 0.5` (DESIGN.md). `imageops::resize`
//! rounds the scaled size per axis, which would break that map by up to half
//! a pixel.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::RigError;
use crate::camera::Intrinsics;

/// The map between a source image and its letterboxed model-size version.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Letterbox {
    pub src_width: u32,
    pub src_height: u32,
    pub dst_width: u32,
    pub dst_height: u32,
    /// Model pixels per source pixel (the same on both axes).
    pub scale: f64,
    /// Model-image position of the source image's left edge, in pixels.
    pub offset_x: f64,
    /// Model-image position of the source image's top edge, in pixels.
    pub offset_y: f64,
}

/// A letterboxed image in the layouts the stages downstream want.
#[derive(Debug, Clone)]
pub struct LetterboxedImage {
    /// 3×H×W (CHW), values in [0, 1], 0 in the padding.
    pub image: Vec<f32>,
    /// H×W, 1 where the pixel centre lies on the source image.
    pub valid: Vec<u8>,
    /// The same image as RGB8 (padding black), for colouring points.
    pub colors: RgbImage,
}

/// Source taps of one model pixel along one axis.
#[derive(Debug, Clone)]
struct Taps {
    first: usize,
    weights: Vec<f32>,
}

impl Letterbox {
    /// The letterbox of a `src_width`×`src_height` image in a
    /// `dst_width`×`dst_height` model input, centred exactly: the source
    /// image centre lands on the model image centre, so a principal point at
    /// the image centre (the paper's assumption when reading intrinsics off
    /// a raymap) stays at the centre. The padding edge may fall mid-pixel;
    /// the validity mask marks pixels whose centre is on the image.
    pub fn new(
        src_width: u32,
        src_height: u32,
        dst_width: u32,
        dst_height: u32,
    ) -> Result<Letterbox, RigError> {
        if src_width == 0 || src_height == 0 || dst_width == 0 || dst_height == 0 {
            return Err(RigError::ImageSize {
                what: format!(
                    "cannot letterbox a {src_width}x{src_height} image to {dst_width}x{dst_height}"
                ),
            });
        }
        let scale =
            (dst_width as f64 / src_width as f64).min(dst_height as f64 / src_height as f64);
        let centred_offset = |dst: u32, src: u32| {
            let free = dst as f64 - src as f64 * scale;
            // The binding axis has free == 0 up to rounding; keep it exactly 0.
            if free.abs() < 1e-9 {
                0.0
            } else {
                (free / 2.0).max(0.0)
            }
        };
        Ok(Letterbox {
            src_width,
            src_height,
            dst_width,
            dst_height,
            scale,
            offset_x: centred_offset(dst_width, src_width),
            offset_y: centred_offset(dst_height, src_height),
        })
    }

    /// Source point (continuous pixel coordinates) -> model image point.
    pub fn to_model(&self, x: f64, y: f64) -> (f64, f64) {
        (
            x * self.scale + self.offset_x,
            y * self.scale + self.offset_y,
        )
    }

    /// Model image point (continuous pixel coordinates) -> source point.
    pub fn to_source(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.offset_x) / self.scale,
            (y - self.offset_y) / self.scale,
        )
    }

    /// Intrinsics of the source camera as seen through the model image.
    /// Distortion coefficients act on normalized coordinates and carry over.
    pub fn intrinsics_to_model(&self, source: &Intrinsics) -> Intrinsics {
        source.scaled_and_shifted(
            self.scale,
            self.scale,
            self.offset_x,
            self.offset_y,
            self.dst_width,
            self.dst_height,
        )
    }

    /// Intrinsics at source resolution from model-image intrinsics (for
    /// example recovered from a predicted raymap).
    pub fn intrinsics_to_source(&self, model: &Intrinsics) -> Intrinsics {
        let inverse = 1.0 / self.scale;
        model.scaled_and_shifted(
            inverse,
            inverse,
            -self.offset_x * inverse,
            -self.offset_y * inverse,
            self.src_width,
            self.src_height,
        )
    }

    /// Whether model pixel (u, v) shows the source image (its centre maps
    /// inside the source), as in the validity mask.
    pub fn is_valid_pixel(&self, u: u32, v: u32) -> bool {
        let (x, y) = self.to_source(u as f64 + 0.5, v as f64 + 0.5);
        inside(x, self.src_width) && inside(y, self.src_height)
    }

    /// Number of model pixels that show the source image (a rectangle of
    /// whole columns times whole rows).
    pub fn valid_count(&self) -> usize {
        let columns = (0..self.dst_width)
            .filter(|&u| inside(self.to_source(u as f64 + 0.5, 0.0).0, self.src_width))
            .count();
        let rows = (0..self.dst_height)
            .filter(|&v| inside(self.to_source(0.0, v as f64 + 0.5).1, self.src_height))
            .count();
        columns * rows
    }

    /// Resample `source` into the model image. The source must have the
    /// letterbox's source size.
    pub fn apply(&self, source: &RgbImage) -> Result<LetterboxedImage, RigError> {
        if source.width() != self.src_width || source.height() != self.src_height {
            return Err(RigError::ImageSize {
                what: format!(
                    "letterbox built for {}x{} images got a {}x{} image",
                    self.src_width,
                    self.src_height,
                    source.width(),
                    source.height()
                ),
            });
        }
        let (src_w, dst_w, dst_h) = (
            self.src_width as usize,
            self.dst_width as usize,
            self.dst_height as usize,
        );
        let columns = axis_taps(self.src_width, self.dst_width, self.scale, self.offset_x);
        let rows = axis_taps(self.src_height, self.dst_height, self.scale, self.offset_y);

        // Horizontal pass, only over source rows some model row reads.
        let mut needed_rows = vec![false; self.src_height as usize];
        for taps in rows.iter().flatten() {
            for k in 0..taps.weights.len() {
                needed_rows[taps.first + k] = true;
            }
        }
        let pixels = source.as_raw();
        let mut horizontal = vec![0f32; self.src_height as usize * dst_w * 3];
        for (y, _) in needed_rows.iter().enumerate().filter(|(_, need)| **need) {
            let src_row = &pixels[y * src_w * 3..(y + 1) * src_w * 3];
            let out_row = &mut horizontal[y * dst_w * 3..(y + 1) * dst_w * 3];
            for (u, taps) in columns.iter().enumerate() {
                let Some(taps) = taps else { continue };
                let mut sum = [0f32; 3];
                for (k, w) in taps.weights.iter().enumerate() {
                    let at = (taps.first + k) * 3;
                    for (c, s) in sum.iter_mut().enumerate() {
                        *s += w * src_row[at + c] as f32;
                    }
                }
                out_row[u * 3..u * 3 + 3].copy_from_slice(&sum);
            }
        }

        // Vertical pass into CHW, mask and RGB8 together.
        let plane = dst_w * dst_h;
        let mut image = vec![0f32; 3 * plane];
        let mut valid = vec![0u8; plane];
        let mut colors = RgbImage::new(self.dst_width, self.dst_height);
        for (v, row_taps) in rows.iter().enumerate() {
            let Some(row_taps) = row_taps else { continue };
            for (u, column_taps) in columns.iter().enumerate() {
                if column_taps.is_none() {
                    continue;
                }
                let mut sum = [0f32; 3];
                for (k, w) in row_taps.weights.iter().enumerate() {
                    let at = ((row_taps.first + k) * dst_w + u) * 3;
                    for (c, s) in sum.iter_mut().enumerate() {
                        *s += w * horizontal[at + c];
                    }
                }
                let index = v * dst_w + u;
                let mut rgb = [0u8; 3];
                for c in 0..3 {
                    let value = (sum[c] / 255.0).clamp(0.0, 1.0);
                    image[c * plane + index] = value;
                    rgb[c] = (value * 255.0).round() as u8;
                }
                valid[index] = 1;
                colors.put_pixel(u as u32, v as u32, image::Rgb(rgb));
            }
        }
        Ok(LetterboxedImage {
            image,
            valid,
            colors,
        })
    }
}

fn inside(x: f64, size: u32) -> bool {
    x >= 0.0 && x < size as f64
}

/// Filter taps for every model pixel along one axis; None where the model
/// pixel centre falls in the padding.
///
/// The filter is area averaging of the linearly interpolated source: the
/// mean of the bilinear reconstruction over the model pixel's footprint
/// (1 / scale source pixels wide). Its weights are the box of the footprint
/// convolved with the linear-interpolation hat, so it reproduces linear
/// ramps exactly: a model pixel reads the source exactly at `to_source` of
/// its centre, with antialiasing when downscaling.
fn axis_taps(src: u32, dst: u32, scale: f64, offset: f64) -> Vec<Option<Taps>> {
    let footprint = 1.0 / scale;
    let radius = footprint / 2.0 + 1.0;
    (0..dst)
        .map(|u| {
            let x = (u as f64 + 0.5 - offset) / scale;
            if !inside(x, src) {
                return None;
            }
            let first = (x - radius - 0.5).floor().max(0.0) as usize;
            let last = ((x + radius - 0.5).ceil().max(0.0) as usize).min(src as usize - 1);
            let mut weights: Vec<f32> = (first..=last)
                .map(|j| area_hat_kernel(j as f64 + 0.5 - x, footprint) as f32)
                .collect();
            let total: f32 = weights.iter().sum();
            // The source pixel nearest x always has positive weight, so
            // total > 0; normalizing also handles taps cut off at the edges.
            for w in &mut weights {
                *w /= total;
            }
            Some(Taps { first, weights })
        })
        .collect()
}

/// Box of width `footprint` convolved with two unit boxes (= the hat of
/// linear interpolation), at offset `d`: the closed form for a convolution
/// of centred boxes, sum over sign patterns of (d + sum s_i w_i / 2)_+^2,
/// up to a constant factor that normalization removes.
fn area_hat_kernel(d: f64, footprint: f64) -> f64 {
    let widths = [footprint, 1.0, 1.0];
    let mut sum = 0.0;
    for signs in 0..8u32 {
        let mut shift = 0.0;
        let mut parity = 1.0;
        for (bit, w) in widths.iter().enumerate() {
            if signs & (1 << bit) != 0 {
                shift -= w / 2.0;
                parity = -parity;
            } else {
                shift += w / 2.0;
            }
        }
        let t = (d + shift).max(0.0);
        sum += parity * t * t;
    }
    (sum / (2.0 * footprint)).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn portrait_fits_height_and_centres_horizontally() {
        let letterbox = Letterbox::new(96, 144, 64, 64).expect("letterbox");
        assert!((letterbox.scale - 64.0 / 144.0).abs() < 1e-15);
        assert_eq!(letterbox.offset_y, 0.0);
        // Content is 42.67 px wide; (64 - 42.67) / 2 = 10.67, so the centres coincide.
        assert!((letterbox.offset_x - (64.0 - 96.0 * 64.0 / 144.0) / 2.0).abs() < 1e-12);
        assert!((letterbox.to_model(48.0, 72.0).0 - 32.0).abs() < 1e-12);
    }

    #[test]
    fn landscape_fits_width_and_centres_vertically() {
        let letterbox = Letterbox::new(1920, 1080, 64, 64).expect("letterbox");
        assert!((letterbox.scale - 1.0 / 30.0).abs() < 1e-15);
        assert_eq!(letterbox.offset_x, 0.0);
        assert!((letterbox.offset_y - 14.0).abs() < 1e-12);
    }

    #[test]
    fn point_maps_are_exact_inverses() {
        for (w, h) in [(96, 144), (144, 96), (1920, 1080), (40, 30)] {
            let letterbox = Letterbox::new(w, h, 64, 48).expect("letterbox");
            for (x, y) in [(0.0, 0.0), (12.25, 7.5), (w as f64, h as f64)] {
                let (mx, my) = letterbox.to_model(x, y);
                let (sx, sy) = letterbox.to_source(mx, my);
                assert!((sx - x).abs() < 1e-9 && (sy - y).abs() < 1e-9);
            }
        }
        // A known point: the source centre lands on the content centre.
        let letterbox = Letterbox::new(96, 144, 64, 64).expect("letterbox");
        let (mx, my) = letterbox.to_model(48.0, 72.0);
        assert!((mx - 32.0).abs() < 1e-12);
        assert!((my - 32.0).abs() < 1e-12);
    }

    #[test]
    fn intrinsics_follow_the_point_map() {
        let source = Intrinsics {
            width: 96,
            height: 144,
            fx: 80.0,
            fy: 82.0,
            cx: 47.0,
            cy: 70.0,
            distortion: Default::default(),
        };
        let letterbox = Letterbox::new(96, 144, 64, 64).expect("letterbox");
        let model = letterbox.intrinsics_to_model(&source);
        assert_eq!((model.width, model.height), (64, 64));
        let point = Vector3::new(0.3, -0.4, 2.5);
        let (x, y) = source.project(&point).expect("in front");
        let expected = letterbox.to_model(x, y);
        let (mx, my) = model.project(&point).expect("in front");
        assert!((mx - expected.0).abs() < 1e-9 && (my - expected.1).abs() < 1e-9);
        let back = letterbox.intrinsics_to_source(&model);
        assert_eq!((back.width, back.height), (96, 144));
        for (a, b) in [
            (back.fx, source.fx),
            (back.fy, source.fy),
            (back.cx, source.cx),
            (back.cy, source.cy),
        ] {
            assert!((a - b).abs() < 1e-9);
        }
    }

    fn mask_matches_content_area(w: u32, h: u32) {
        let letterbox = Letterbox::new(w, h, 64, 64).expect("letterbox");
        let image = RgbImage::from_pixel(w, h, image::Rgb([200, 100, 50]));
        let boxed = letterbox.apply(&image).expect("apply");
        let count = boxed.valid.iter().filter(|&&m| m == 1).count();
        assert_eq!(count, letterbox.valid_count());
        let area = w as f64 * letterbox.scale * h as f64 * letterbox.scale;
        // Whole-pixel mask of a fractional-size rectangle: within one row and
        // one column of the exact area.
        let slack = (w.max(h) as f64 * letterbox.scale) + 1.0;
        assert!(
            (count as f64 - area).abs() <= slack,
            "{w}x{h}: mask {count} vs area {area}"
        );
        // Padding is 0 in the image, a flat source stays flat in the content.
        let plane = 64 * 64;
        for (index, &m) in boxed.valid.iter().enumerate() {
            let rgb = [
                boxed.image[index],
                boxed.image[plane + index],
                boxed.image[2 * plane + index],
            ];
            if m == 1 {
                for (value, expected) in rgb.iter().zip([200.0, 100.0, 50.0]) {
                    assert!((value * 255.0 - expected).abs() < 1e-3);
                }
            } else {
                assert_eq!(rgb, [0.0; 3]);
            }
        }
    }

    #[test]
    fn mask_counts_portrait_and_landscape() {
        mask_matches_content_area(96, 144);
        mask_matches_content_area(144, 96);
        mask_matches_content_area(1920, 1080);
        mask_matches_content_area(32, 16); // upscaling
        let letterbox = Letterbox::new(96, 144, 64, 64).expect("letterbox");
        // 42.67 px of content from x = 10.67 to 53.33: pixel centres 11.5..=52.5, all rows.
        assert_eq!(letterbox.valid_count(), 42 * 64);
    }

    #[test]
    fn resampling_follows_the_point_map() {
        // Red = source column index, so the red value at a continuous source
        // x is x - 0.5 (pixel centres). The filter reproduces linear ramps,
        // so each interior model pixel must read the ramp at to_source(its
        // centre): the sampling positions match the map.
        let (w, h) = (200u32, 120u32);
        let image = RgbImage::from_fn(w, h, |x, _| image::Rgb([x as u8, 0, 0]));
        for (dst_w, dst_h) in [(64, 64), (48, 80), (400, 300)] {
            let letterbox = Letterbox::new(w, h, dst_w, dst_h).expect("letterbox");
            let boxed = letterbox.apply(&image).expect("apply");
            // Exact wherever the filter support stays inside the image.
            let radius = 0.5 / letterbox.scale + 1.0;
            let mut checked = 0;
            for u in 0..dst_w {
                let (x, _) = letterbox.to_source(u as f64 + 0.5, 0.0);
                if x - radius < 0.0 || x + radius > w as f64 {
                    continue;
                }
                let v = dst_h / 2;
                let value = boxed.image[(v * dst_w + u) as usize] as f64 * 255.0;
                assert!(
                    (value - (x - 0.5)).abs() < 1e-3,
                    "{dst_w}x{dst_h} u={u}: {value} vs {}",
                    x - 0.5
                );
                checked += 1;
            }
            assert!(checked > dst_w / 2);
        }
    }

    #[test]
    fn downscaling_averages_away_fine_stripes() {
        // Alternating black/white columns, 4x smaller: every interior model
        // pixel is mid grey (no aliasing into stripes).
        let image = RgbImage::from_fn(256, 64, |x, _| {
            image::Rgb([if x % 2 == 0 { 0 } else { 255 }; 3])
        });
        let letterbox = Letterbox::new(256, 64, 64, 16).expect("letterbox");
        let boxed = letterbox.apply(&image).expect("apply");
        for u in 2..62 {
            let value = boxed.image[(8 * 64 + u) as usize];
            assert!((value - 0.5).abs() < 0.02, "u={u}: {value}");
        }
    }

    #[test]
    fn rejects_empty_and_mismatched_images() {
        assert!(Letterbox::new(0, 10, 64, 64).is_err());
        let letterbox = Letterbox::new(10, 10, 64, 64).expect("letterbox");
        assert!(letterbox.apply(&RgbImage::new(11, 10)).is_err());
    }
}
