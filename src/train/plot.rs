//! Loss curve as a PNG, drawn by hand (axes, grid, polylines) with `image`:
//! no plotting crate. Colours: total black, pointmap blue, pose red, rig green;
//! y on a symmetric log scale (see `symlog`), grid at tenths of the range.

use std::path::Path;

use image::{Rgb, RgbImage};

use super::trainer::StepRecord;
use super::TrainError;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 450;
const MARGIN: i64 = 40;

fn put(image: &mut RgbImage, x: i64, y: i64, colour: Rgb<u8>) {
    if x >= 0 && y >= 0 && x < image.width() as i64 && y < image.height() as i64 {
        image.put_pixel(x as u32, y as u32, colour);
    }
}

/// Bresenham line.
fn line(image: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), colour: Rgb<u8>) {
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        put(image, x, y, colour);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Running mean over a window of `k` points, so noisy single-sample losses
/// read as a trend.
fn smooth(values: &[f64], k: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(values.len());
    let mut sum = 0.0;
    for (i, v) in values.iter().enumerate() {
        sum += v;
        if i >= k {
            sum -= values[i - k];
        }
        out.push(sum / (i + 1).min(k) as f64);
    }
    out
}

/// `sign(v) ln(1 + |v|)`: a log scale that keeps the negative values the
/// `−α log C` term can produce, so early large losses do not flatten the rest.
fn symlog(v: f64) -> f64 {
    v.signum() * v.abs().ln_1p()
}

/// Draws the loss terms against the step; the y range spans the smoothed
/// curves (symlog), with a grid line at every tenth of it and at y = 0 if in range.
pub fn render_loss_plot(records: &[StepRecord]) -> RgbImage {
    let mut image = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let (left, top) = (MARGIN, MARGIN / 2);
    let (right, bottom) = (WIDTH as i64 - MARGIN / 2, HEIGHT as i64 - MARGIN);
    let window = (records.len() / 50).max(1);
    let series: Vec<(Vec<f64>, Rgb<u8>)> = [
        (
            records.iter().map(|r| r.loss.total).collect::<Vec<_>>(),
            Rgb([0, 0, 0]),
        ),
        (
            records.iter().map(|r| r.loss.pointmap).collect(),
            Rgb([40, 80, 220]),
        ),
        (
            records.iter().map(|r| r.loss.pose).collect(),
            Rgb([210, 40, 40]),
        ),
        (
            records.iter().map(|r| r.loss.rig).collect(),
            Rgb([30, 160, 60]),
        ),
    ]
    .into_iter()
    .map(|(v, c)| (smooth(&v, window).into_iter().map(symlog).collect(), c))
    .collect();
    let finite = series
        .iter()
        .flat_map(|(v, _)| v.iter())
        .filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let first = records.first().map_or(0, |r| r.step) as f64;
    let last = records.last().map_or(1, |r| r.step) as f64;
    let span = (last - first).max(1.0);
    let to_px = |step: f64, value: f64| {
        let x = left as f64 + (step - first) / span * (right - left) as f64;
        let y = bottom as f64 - (value - lo) / (hi - lo) * (bottom - top) as f64;
        (x.round() as i64, y.round() as i64)
    };
    let grid = Rgb([225, 225, 225]);
    for k in 0..=10 {
        let y = bottom - (bottom - top) * k / 10;
        line(&mut image, (left, y), (right, y), grid);
        let x = left + (right - left) * k / 10;
        line(&mut image, (x, top), (x, bottom), grid);
    }
    if lo < 0.0 && hi > 0.0 {
        let (_, y) = to_px(first, 0.0);
        line(&mut image, (left, y), (right, y), Rgb([150, 150, 150]));
    }
    let axis = Rgb([0, 0, 0]);
    line(&mut image, (left, top), (left, bottom), axis);
    line(&mut image, (left, bottom), (right, bottom), axis);
    for (values, colour) in &series {
        let mut previous: Option<(i64, i64)> = None;
        for (record, value) in records.iter().zip(values) {
            if !value.is_finite() {
                previous = None;
                continue;
            }
            let point = to_px(record.step as f64, *value);
            if let Some(p) = previous {
                line(&mut image, p, point, *colour);
            }
            previous = Some(point);
        }
    }
    image
}

/// Writes the plot to `path` (PNG).
pub fn write_loss_plot(records: &[StepRecord], path: &Path) -> Result<(), TrainError> {
    render_loss_plot(records)
        .save(path)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))
}
