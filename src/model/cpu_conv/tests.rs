//! The CPU conv kernels against candle's ops.

use candle_core::{Device, Tensor};

use super::*;

fn values(len: usize, salt: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i * 7919 + salt * 31) % 211) as f32) / 105.0 - 1.0)
        .collect()
}

fn tensor(shape: &[usize], salt: usize) -> Tensor {
    let len = shape.iter().product();
    Tensor::from_vec(values(len, salt), shape, &Device::Cpu).expect("tensor")
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("diff")
}

#[test]
fn same_convs_match_candle_on_both_paths() {
    // (frames, c_in, c_out, h, w): batched and single-frame paths,
    // widths below, at and past one 16-pixel segment and not a multiple
    // of it, oc blocks full and partial, 1×1 images.
    let shapes = [
        (3, 5, 7, 6, 9),
        (1, 4, 3, 5, 4),
        (4, 2, 2, 1, 1),
        (2, 6, 16, 7, 37),
        (1, 8, 9, 3, 32),
        (3, 3, 8, 17, 16),
    ];
    for (n, c_in, c_out, h, w) in shapes {
        let x = tensor(&[n, c_in, h, w], 1);
        let b = tensor(&[c_out], 3);
        let residual = tensor(&[n, c_out, h, w], 5);
        for k in [1, 3] {
            let kernel = tensor(&[c_out, c_in, k, k], 2 + k);
            for relu in [false, true] {
                let input = if relu {
                    x.relu().expect("relu")
                } else {
                    x.clone()
                };
                let plain = input
                    .conv2d(&kernel, k / 2, 1, 1, 1)
                    .and_then(|y| y.broadcast_add(&b.reshape((1, c_out, 1, 1))?))
                    .expect("candle");
                let with_residual = (&plain + &residual).expect("add");
                for allow_direct in [true, false] {
                    for (skip, expected) in [(None, &plain), (Some(&residual), &with_residual)] {
                        let got =
                            conv_same_with(&x, &kernel, Some(&b), relu, skip, allow_direct, None)
                                .expect("conv")
                                .expect("cpu f32");
                        let diff = max_diff(expected, &got);
                        assert!(
                            diff < 1e-4,
                            "k{k} relu {relu} residual {} direct {allow_direct} \
                             ({n},{c_in},{c_out},{h},{w}): {diff}",
                            skip.is_some()
                        );
                    }
                }
            }
        }
        // No bias.
        let kernel = tensor(&[c_out, c_in, 3, 3], 9);
        let expected = x.conv2d(&kernel, 1, 1, 1, 1).expect("candle");
        let got = conv_same_fused(&x, &kernel, None, false, None)
            .expect("conv")
            .expect("cpu f32");
        assert!(
            max_diff(&expected, &got) < 1e-4,
            "no bias ({n},{c_in},{c_out},{h},{w})"
        );
    }
}

#[test]
fn conv_of_a_resized_map_matches_resize_then_conv() {
    // (frames, c_in, c_out, h_in, w_in, h, w): up x2 as in the DPT head,
    // batched and single-frame, a non-integer factor, and a downsize.
    for (n, c_in, c_out, h_in, w_in, h, w) in [
        (3, 4, 9, 8, 8, 16, 16),
        (1, 3, 5, 5, 7, 10, 14),
        (2, 2, 3, 6, 5, 9, 17),
        (2, 3, 8, 9, 9, 4, 6),
    ] {
        let x = tensor(&[n, c_in, h_in, w_in], 1);
        let b = tensor(&[c_out], 3);
        for k in [1, 3] {
            let kernel = tensor(&[c_out, c_in, k, k], 2 + k);
            let expected = x
                .upsample_bilinear2d(h, w, true)
                .and_then(|r| r.conv2d(&kernel, k / 2, 1, 1, 1))
                .and_then(|y| y.broadcast_add(&b.reshape((1, c_out, 1, 1))?))
                .expect("candle");
            for allow_direct in [true, false] {
                let got = conv_same_with(
                    &x,
                    &kernel,
                    Some(&b),
                    false,
                    None,
                    allow_direct,
                    Some((h, w)),
                )
                .expect("conv")
                .expect("cpu f32");
                assert_eq!(got.dims(), expected.dims());
                let diff = max_diff(&expected, &got);
                assert!(
                    diff < 1e-4,
                    "k{k} direct {allow_direct} ({n},{c_in},{c_out},{h_in}x{w_in}->{h}x{w}): {diff}"
                );
            }
        }
    }
}

#[test]
fn residual_of_the_wrong_shape_is_an_error() {
    let x = tensor(&[1, 2, 4, 4], 1);
    let kernel = tensor(&[3, 2, 3, 3], 2);
    let residual = tensor(&[1, 2, 4, 4], 3);
    assert!(conv_same_fused(&x, &kernel, None, false, Some(&residual)).is_err());
}

#[test]
fn strided_conv_matches_candle() {
    for (n, c_in, c_out, h, w, stride) in [
        (2, 5, 7, 8, 8, 2),
        (1, 3, 4, 7, 9, 2),
        (3, 2, 3, 5, 6, 3),
        (1, 1, 1, 1, 1, 2),
    ] {
        let x = tensor(&[n, c_in, h, w], 1);
        let kernel = tensor(&[c_out, c_in, 3, 3], 2);
        let b = tensor(&[c_out], 3);
        let expected = x
            .conv2d(&kernel, 1, stride, 1, 1)
            .and_then(|y| y.broadcast_add(&b.reshape((1, c_out, 1, 1))?))
            .expect("candle");
        let got = conv3x3_strided(&x, &kernel, Some(&b), stride)
            .expect("conv")
            .expect("cpu f32");
        assert_eq!(expected.dims(), got.dims());
        let diff = max_diff(&expected, &got);
        assert!(
            diff < 1e-4,
            "({n},{c_in},{c_out},{h},{w}) stride {stride}: {diff}"
        );
    }
}

#[test]
fn token_projection_and_patch_upsample_match_candle() {
    let (n, rows, cols, c) = (3, 2, 5, 6);
    let tokens = tensor(&[n, rows * cols, c], 1);
    let map = tokens
        .transpose(1, 2)
        .and_then(|t| t.reshape((n, c, rows, cols)))
        .expect("map");
    let kernel = tensor(&[4, c, 1, 1], 2);
    let b = tensor(&[4], 3);
    let expected = map
        .conv2d(&kernel, 0, 1, 1, 1)
        .and_then(|y| y.broadcast_add(&b.reshape((1, 4, 1, 1))?))
        .expect("candle");
    let got = tokens_conv1x1(&tokens, &kernel, Some(&b), rows, cols)
        .expect("projection")
        .expect("cpu f32");
    assert!(max_diff(&expected, &got) < 1e-5);
    for k in [2, 4] {
        let up = tensor(&[c, 3, k, k], 4 + k);
        let up_bias = tensor(&[3], 5);
        let expected = map
            .conv_transpose2d(&up, 0, 0, k, 1)
            .and_then(|y| y.broadcast_add(&up_bias.reshape((1, 3, 1, 1))?))
            .expect("candle");
        let got = patch_upsample(&map, &up, &up_bias)
            .expect("upsample")
            .expect("cpu f32");
        assert_eq!(expected.dims(), got.dims());
        assert!(max_diff(&expected, &got) < 1e-5, "k {k}");
    }
}

#[test]
fn resize_matches_candle() {
    for (n, c, h, w) in [(3, 5, 6, 9), (1, 4, 5, 4), (4, 2, 1, 1)] {
        let x = tensor(&[n, c, h, w], 1);
        let expected = x
            .upsample_bilinear2d(2 * h + 1, 3 * w, true)
            .expect("candle resize");
        let got = resize_bilinear_align_corners(&x, 2 * h + 1, 3 * w)
            .expect("resize")
            .expect("cpu f32");
        let diff = max_diff(&expected, &got);
        assert!(diff < 1e-5, "resize ({n},{c},{h},{w}): {diff}");
    }
}
