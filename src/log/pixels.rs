//! Turn an image payload into RGB pixels.

use image::RgbImage;

use super::messages::{ImageFormat, ImagePayload};

/// Decode a compressed (JPEG, PNG) or raw (rgb8, bgr8, rgba8, bgra8, mono8, mono16) image to RGB8.
pub fn decode_rgb(payload: &ImagePayload) -> Result<RgbImage, String> {
    match &payload.format {
        ImageFormat::Compressed(format) => {
            let hint = match format.to_ascii_lowercase().as_str() {
                f if f.contains("jpeg") || f.contains("jpg") => Some(image::ImageFormat::Jpeg),
                f if f.contains("png") => Some(image::ImageFormat::Png),
                _ => None,
            };
            let decoded = match hint {
                Some(fmt) => image::load_from_memory_with_format(&payload.data, fmt),
                None => image::load_from_memory(&payload.data),
            }
            .map_err(|e| format!("cannot decode {format:?} image: {e}"))?;
            Ok(decoded.into_rgb8())
        }
        ImageFormat::Raw {
            width,
            height,
            step,
            encoding,
            big_endian,
        } => raw_to_rgb(*width, *height, *step, encoding, *big_endian, &payload.data),
    }
}

fn raw_to_rgb(
    width: u32,
    height: u32,
    step: u32,
    encoding: &str,
    big_endian: bool,
    data: &[u8],
) -> Result<RgbImage, String> {
    let bytes_per_pixel = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        other => return Err(format!("unsupported raw image encoding '{other}'")),
    };
    if width == 0 || height == 0 {
        return Err(format!("raw image has an empty size {width}x{height}"));
    }
    // Checked: a corrupt size must give an error, not wrap past the length check.
    let too_large = || format!("raw image size {width}x{height} is too large");
    let row_bytes = (width as usize)
        .checked_mul(bytes_per_pixel)
        .ok_or_else(too_large)?;
    let step = if step == 0 { row_bytes } else { step as usize };
    if step < row_bytes {
        return Err(format!(
            "row step {step} is smaller than width x {bytes_per_pixel} bytes = {row_bytes}"
        ));
    }
    let needed = step
        .checked_mul(height as usize - 1)
        .and_then(|rows| rows.checked_add(row_bytes))
        .ok_or_else(too_large)?;
    if data.len() < needed {
        return Err(format!(
            "raw {encoding} image {width}x{height} needs {needed} bytes, message has {}",
            data.len()
        ));
    }
    let mut rgb = Vec::with_capacity(width as usize * height as usize * 3);
    for row in 0..height as usize {
        let line = &data[row * step..row * step + row_bytes];
        match encoding {
            "rgb8" => rgb.extend_from_slice(line),
            "bgr8" => line
                .chunks_exact(3)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            "rgba8" => line
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&p[..3])),
            "bgra8" => line
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            "mono8" | "8UC1" => line
                .iter()
                .for_each(|g| rgb.extend_from_slice(&[*g, *g, *g])),
            _ => line.chunks_exact(2).for_each(|p| {
                let value = if big_endian {
                    u16::from_be_bytes([p[0], p[1]])
                } else {
                    u16::from_le_bytes([p[0], p[1]])
                };
                let g = (value >> 8) as u8;
                rgb.extend_from_slice(&[g, g, g]);
            }),
        }
    }
    RgbImage::from_raw(width, height, rgb)
        .ok_or_else(|| "raw image buffer size mismatch".to_string())
}

/// Image size from the header of a compressed image, without decoding pixels.
pub fn peek_size(payload: &ImagePayload) -> Option<(u32, u32)> {
    match &payload.format {
        ImageFormat::Raw { width, height, .. } => Some((*width, *height)),
        ImageFormat::Compressed(_) => image::ImageReader::new(std::io::Cursor::new(&payload.data))
            .with_guessed_format()
            .ok()?
            .into_dimensions()
            .ok(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> ImagePayload {
        ImagePayload {
            stamp_ns: 0,
            frame_id: "cam".into(),
            format: ImageFormat::Raw {
                width,
                height,
                step,
                encoding: encoding.into(),
                big_endian: false,
            },
            data,
        }
    }

    #[test]
    fn raw_encodings_map_to_rgb() {
        let bgr = decode_rgb(&raw("bgr8", 1, 1, 3, vec![1, 2, 3])).unwrap();
        assert_eq!(bgr.get_pixel(0, 0).0, [3, 2, 1]);
        let rgba = decode_rgb(&raw("rgba8", 2, 1, 8, vec![1, 2, 3, 4, 5, 6, 7, 8])).unwrap();
        assert_eq!(rgba.get_pixel(1, 0).0, [5, 6, 7]);
        let mono = decode_rgb(&raw("mono8", 1, 2, 4, vec![9, 0, 0, 0, 10])).unwrap();
        assert_eq!(mono.get_pixel(0, 1).0, [10, 10, 10]);
        let mono16 = decode_rgb(&raw("mono16", 1, 1, 2, 0xABCDu16.to_le_bytes().to_vec())).unwrap();
        assert_eq!(mono16.get_pixel(0, 0).0, [0xAB; 3]);
    }

    #[test]
    fn short_raw_buffer_is_an_error() {
        let err = decode_rgb(&raw("rgb8", 4, 4, 12, vec![0; 20])).unwrap_err();
        assert!(err.contains("needs 48 bytes"), "{err}");
        assert!(decode_rgb(&raw("yuv422", 1, 1, 2, vec![0; 2]))
            .unwrap_err()
            .contains("unsupported"));
    }

    #[test]
    fn a_huge_claimed_size_is_an_error_not_an_overflow() {
        let huge = 1u32 << 31;
        for (width, height, step) in [
            (huge, huge, 0),
            (u32::MAX, u32::MAX, u32::MAX),
            (1, huge, huge),
        ] {
            let err = decode_rgb(&raw("rgba8", width, height, step, Vec::new())).unwrap_err();
            assert!(
                ["too large", "needs", "smaller than"]
                    .iter()
                    .any(|s| err.contains(s)),
                "{err}"
            );
        }
    }

    #[test]
    fn bad_jpeg_is_an_error() {
        let payload = ImagePayload {
            stamp_ns: 0,
            frame_id: "cam".into(),
            format: ImageFormat::Compressed("jpeg".into()),
            data: vec![0xFF, 0xD8, 0xFF, 0x00, 1, 2, 3],
        };
        assert!(decode_rgb(&payload).unwrap_err().contains("cannot decode"));
    }
}
