//! Flat parameter vectors as bytes: little-endian f32, or bfloat16 for half the bytes.

use thiserror::Error;

use crate::v1::Codec;

/// Why a byte payload could not be decoded into parameters.
#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    /// The codec is unset or unknown.
    #[error("unsupported codec {0}")]
    UnsupportedCodec(i32),
    /// The payload does not hold exactly the expected number of values.
    #[error("payload of {bytes} bytes does not hold {expected} values of {width} bytes")]
    WrongLength {
        /// Bytes received.
        bytes: usize,
        /// Values expected.
        expected: usize,
        /// Bytes per value.
        width: usize,
    },
    /// A value is NaN or infinite.
    #[error("value {index} is not finite ({value})")]
    NotFinite {
        /// Position in the parameter order.
        index: usize,
        /// The value.
        value: f32,
    },
}

/// Bytes per value of a codec.
pub fn width(codec: Codec) -> Option<usize> {
    match codec {
        Codec::F32Le => Some(4),
        Codec::Bf16Le => Some(2),
        Codec::Unspecified => None,
    }
}

/// Encodes values with `codec` (which must not be `Unspecified`).
pub fn encode(values: &[f32], codec: Codec) -> Vec<u8> {
    match codec {
        Codec::F32Le => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        Codec::Bf16Le => values.iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()).collect(),
        Codec::Unspecified => panic!("encode needs a concrete codec"),
    }
}

/// Decodes exactly `expected` values, refusing wrong lengths and non-finite values.
pub fn decode(bytes: &[u8], codec: i32, expected: usize) -> Result<Vec<f32>, DecodeError> {
    let codec = Codec::try_from(codec).map_err(|_| DecodeError::UnsupportedCodec(codec))?;
    let width = width(codec).ok_or(DecodeError::UnsupportedCodec(codec as i32))?;
    if bytes.len() != expected * width {
        return Err(DecodeError::WrongLength { bytes: bytes.len(), expected, width });
    }
    let values: Vec<f32> = match codec {
        Codec::F32Le => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Codec::Bf16Le => bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        Codec::Unspecified => unreachable!("refused above"),
    };
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(DecodeError::NotFinite { index, value });
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trips_exactly() {
        let values = vec![0.0, -1.5, 3.25e-7, f32::MAX, f32::MIN_POSITIVE];
        let bytes = encode(&values, Codec::F32Le);
        assert_eq!(bytes.len(), 20);
        assert_eq!(decode(&bytes, Codec::F32Le as i32, 5).unwrap(), values);
    }

    #[test]
    fn bf16_keeps_three_significant_digits() {
        let values = vec![1.0, -0.123_456, 1234.5];
        let decoded = decode(&encode(&values, Codec::Bf16Le), Codec::Bf16Le as i32, 3).unwrap();
        for (a, b) in values.iter().zip(decoded) {
            assert!((a - b).abs() <= a.abs() / 128.0, "{a} vs {b}");
        }
    }

    #[test]
    fn bad_payloads_are_refused() {
        let good = encode(&[1.0, 2.0], Codec::F32Le);
        assert!(matches!(decode(&good, Codec::F32Le as i32, 3), Err(DecodeError::WrongLength { .. })));
        assert_eq!(decode(&good, 0, 2), Err(DecodeError::UnsupportedCodec(0)));
        assert_eq!(decode(&good, 9, 2), Err(DecodeError::UnsupportedCodec(9)));
        let nan = encode(&[1.0, f32::NAN], Codec::F32Le);
        assert!(matches!(decode(&nan, Codec::F32Le as i32, 2), Err(DecodeError::NotFinite { index: 1, .. })));
        let inf = encode(&[f32::INFINITY], Codec::Bf16Le);
        assert!(matches!(decode(&inf, Codec::Bf16Le as i32, 1), Err(DecodeError::NotFinite { index: 0, .. })));
    }
}
