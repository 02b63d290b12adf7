//! CDR decoding (plain XCDR1, as ROS 2 writes it) straight from a message's
//! bytes. The `cdr` crate sizes a string or byte buffer by its length prefix
//! and zero-fills it before it checks that the bytes are there, so one
//! corrupt prefix in a log cost up to 4 GiB before the error. This reader
//! borrows strings and byte buffers from the message and checks every length
//! against what is left, so a corrupt message is an error that costs nothing.
//! Encoding still goes through the `cdr` crate.

use std::fmt;

use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};

/// Bytes before the CDR data: representation id (2), options (2).
const ENCAPSULATION_HEADER: usize = 4;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError(String);

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CdrError {}

impl de::Error for CdrError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        CdrError(msg.to_string())
    }
}

type Result<T> = std::result::Result<T, CdrError>;

/// Decodes one message: the encapsulation header, then `T` in the byte
/// order it names. Trailing bytes are left unread, as ROS 2 readers do.
pub fn decode<'de, T: de::Deserialize<'de>>(bytes: &'de [u8]) -> Result<T> {
    if bytes.len() < ENCAPSULATION_HEADER {
        return Err(CdrError(format!(
            "{} bytes: shorter than the CDR encapsulation header",
            bytes.len()
        )));
    }
    let little_endian = match bytes[1] {
        0 | 2 => false, // CDR_BE, PL_CDR_BE
        1 | 3 => true,  // CDR_LE, PL_CDR_LE
        other => return Err(CdrError(format!("unknown CDR encapsulation {other:#04x}"))),
    };
    let mut reader = Reader {
        data: &bytes[ENCAPSULATION_HEADER..],
        pos: 0,
        little_endian,
    };
    T::deserialize(&mut reader)
}

struct Reader<'de> {
    /// The data after the encapsulation header: alignment counts from its start.
    data: &'de [u8],
    pos: usize,
    little_endian: bool,
}

impl<'de> Reader<'de> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'de [u8]> {
        let left = self.data.len() - self.pos;
        if n > left {
            return Err(CdrError(format!(
                "{what} of {n} bytes at offset {} runs past the message ({left} bytes left)",
                self.pos + ENCAPSULATION_HEADER
            )));
        }
        let slice = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(slice)
    }

    /// Skips the padding before a primitive of `size` bytes (1, 2, 4 or 8).
    fn align(&mut self, size: usize) -> Result<()> {
        let padding = (size - self.pos % size) % size;
        self.take(padding, "padding").map(|_| ())
    }

    fn primitive<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N)?;
        let mut raw = [0u8; N];
        raw.copy_from_slice(self.take(N, "a number")?);
        if !self.little_endian {
            raw.reverse();
        }
        Ok(raw) // little-endian from here on
    }

    fn length(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.primitive::<4>()?) as usize)
    }

    fn bytes(&mut self) -> Result<&'de [u8]> {
        let len = self.length()?;
        self.take(len, "a byte sequence")
    }

    fn string(&mut self) -> Result<&'de str> {
        let len = self.length()?;
        let raw = self.take(len, "a string")?;
        // The length counts the terminating NUL.
        let text = raw.strip_suffix(&[0]).unwrap_or(raw);
        std::str::from_utf8(text).map_err(|e| CdrError(format!("a string is not UTF-8: {e}")))
    }
}

macro_rules! primitive {
    ($method:ident, $visit:ident, $ty:ty) => {
        fn $method<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
            let raw = self.primitive::<{ std::mem::size_of::<$ty>() }>()?;
            visitor.$visit(<$ty>::from_le_bytes(raw))
        }
    };
}

impl<'de> de::Deserializer<'de> for &mut Reader<'de> {
    type Error = CdrError;

    fn deserialize_any<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value> {
        Err(CdrError("CDR is not self-describing".into()))
    }

    fn deserialize_bool<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        match self.take(1, "a bool")?[0] {
            0 => visitor.visit_bool(false),
            1 => visitor.visit_bool(true),
            other => Err(CdrError(format!("{other} is not a CDR bool"))),
        }
    }

    primitive!(deserialize_u8, visit_u8, u8);
    primitive!(deserialize_u16, visit_u16, u16);
    primitive!(deserialize_u32, visit_u32, u32);
    primitive!(deserialize_u64, visit_u64, u64);
    primitive!(deserialize_i8, visit_i8, i8);
    primitive!(deserialize_i16, visit_i16, i16);
    primitive!(deserialize_i32, visit_i32, i32);
    primitive!(deserialize_i64, visit_i64, i64);
    primitive!(deserialize_f32, visit_f32, f32);
    primitive!(deserialize_f64, visit_f64, f64);

    fn deserialize_char<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        let byte = self.take(1, "a char")?[0];
        if byte.is_ascii() {
            visitor.visit_char(byte as char)
        } else {
            Err(CdrError(format!("{byte:#04x} is not a CDR char")))
        }
    }

    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        visitor.visit_borrowed_str(self.string()?)
    }

    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        self.deserialize_str(visitor)
    }

    fn deserialize_bytes<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        visitor.visit_borrowed_bytes(self.bytes()?)
    }

    fn deserialize_byte_buf<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        self.deserialize_bytes(visitor)
    }

    fn deserialize_option<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value> {
        Err(CdrError("CDR has no optional fields".into()))
    }

    fn deserialize_unit<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        visitor.visit_unit()
    }

    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value> {
        visitor.visit_unit()
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value> {
        visitor.visit_newtype_struct(self)
    }

    fn deserialize_seq<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value> {
        let len = self.length()?;
        // Every element takes at least one byte, so a longer count is corrupt;
        // checked here so that nothing sized by it is made.
        let left = self.data.len() - self.pos;
        if len > left {
            return Err(CdrError(format!(
                "a sequence of {len} elements at offset {} cannot fit in the {left} bytes left",
                self.pos + ENCAPSULATION_HEADER
            )));
        }
        self.deserialize_tuple(len, visitor)
    }

    fn deserialize_tuple<V: Visitor<'de>>(self, len: usize, visitor: V) -> Result<V::Value> {
        visitor.visit_seq(Elements {
            reader: self,
            left: len,
        })
    }

    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        len: usize,
        visitor: V,
    ) -> Result<V::Value> {
        self.deserialize_tuple(len, visitor)
    }

    fn deserialize_map<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value> {
        Err(CdrError("CDR has no maps".into()))
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value> {
        self.deserialize_tuple(fields.len(), visitor)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        _visitor: V,
    ) -> Result<V::Value> {
        Err(CdrError("enums are not read from CDR here".into()))
    }

    fn deserialize_identifier<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value> {
        Err(CdrError("CDR has no field names".into()))
    }

    fn deserialize_ignored_any<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value> {
        Err(CdrError("CDR fields cannot be skipped unread".into()))
    }

    fn is_human_readable(&self) -> bool {
        false
    }
}

struct Elements<'a, 'de> {
    reader: &'a mut Reader<'de>,
    left: usize,
}

impl<'de> SeqAccess<'de> for Elements<'_, 'de> {
    type Error = CdrError;

    fn next_element_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<Option<T::Value>> {
        if self.left == 0 {
            return Ok(None);
        }
        self.left -= 1;
        seed.deserialize(&mut *self.reader).map(Some)
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.left)
    }
}

#[cfg(test)]
mod tests {
    use super::decode;
    use super::*;
    use crate::log::ros2::{
        CompressedImage, Header, Image, PointCloud2, PointField, Quaternion, TfMessage, Time,
        Transform, TransformStamped, Vector3,
    };

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 12,
                nanosec: 345,
            },
            frame_id: "cam_front_left".into(),
        }
    }

    fn tf() -> TfMessage {
        let stamped = |child: &str, x: f64| TransformStamped {
            header: header(),
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 { x, y: -0.5, z: 1.5 },
                rotation: Quaternion {
                    x: 0.0,
                    y: 0.1,
                    z: 0.2,
                    w: 0.97,
                },
            },
        };
        TfMessage {
            transforms: vec![stamped("cam_a", 1.0), stamped("cam_b", 2.0)],
        }
    }

    fn image() -> Image {
        Image {
            header: header(),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).collect(),
        }
    }

    fn cloud() -> PointCloud2 {
        PointCloud2 {
            header: header(),
            height: 1,
            width: 2,
            fields: vec![PointField {
                name: "x".into(),
                offset: 0,
                datatype: 7,
                count: 1,
            }],
            is_bigendian: false,
            point_step: 4,
            row_step: 8,
            data: vec![1, 2, 3, 4, 5, 6, 7, 8],
            is_dense: true,
        }
    }

    /// Ours and the `cdr` crate's decoder agree, in both byte orders.
    fn agrees<T>(message: &T)
    where
        T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + fmt::Debug,
    {
        let little = cdr::serialize::<_, _, cdr::CdrLe>(message, cdr::Infinite).unwrap();
        let big = cdr::serialize::<_, _, cdr::CdrBe>(message, cdr::Infinite).unwrap();
        for bytes in [&little, &big] {
            let ours: T = decode(bytes).unwrap();
            let theirs: T = cdr::deserialize(bytes).unwrap();
            assert_eq!(&ours, message);
            assert_eq!(ours, theirs);
            // Every cut short of the whole message is an error, never a panic.
            for cut in 0..bytes.len() {
                assert!(decode::<T>(&bytes[..cut]).is_err(), "cut at {cut}");
            }
        }
    }

    #[test]
    fn decodes_what_the_cdr_crate_encodes() {
        agrees(&tf());
        agrees(&image());
        agrees(&cloud());
        agrees(&CompressedImage {
            header: header(),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff],
        });
    }

    #[test]
    fn truncation_is_an_error() {
        let bytes = cdr::serialize::<_, _, cdr::CdrLe>(&image(), cdr::Infinite).unwrap();
        let error = decode::<Image>(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(error.0.contains("runs past the message"), "{error}");
        assert!(decode::<Image>(&[0, 1]).is_err());
        assert!(
            decode::<Image>(&[0, 9, 0, 0]).is_err(),
            "unknown encapsulation"
        );
    }

    #[test]
    fn a_huge_length_prefix_is_an_error_not_an_allocation() {
        let mut bytes = cdr::serialize::<_, _, cdr::CdrLe>(&image(), cdr::Infinite).unwrap();
        // The frame_id's length prefix sits after the 4-byte header and the stamp.
        assert_eq!(&bytes[12..16], &15u32.to_le_bytes());
        bytes[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        let error = decode::<Image>(&bytes).unwrap_err();
        assert!(error.0.contains("4294967295 bytes"), "{error}");

        let mut bytes = cdr::serialize::<_, _, cdr::CdrLe>(&tf(), cdr::Infinite).unwrap();
        bytes[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        let error = decode::<TfMessage>(&bytes).unwrap_err();
        assert!(error.0.contains("cannot fit"), "{error}");
    }

    #[test]
    fn strings_lose_their_terminator_and_must_be_utf8() {
        let mut bytes = cdr::serialize::<_, _, cdr::CdrLe>(&header(), cdr::Infinite).unwrap();
        let back: Header = decode(&bytes).unwrap();
        assert_eq!(back.frame_id, "cam_front_left");
        bytes[16] = 0xff; // the first letter of frame_id
        assert!(decode::<Header>(&bytes).unwrap_err().0.contains("UTF-8"));
    }
}
