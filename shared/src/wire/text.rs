//! Fixed-size, NUL-padded UTF-8 text fields.

/// Why a fixed-size text field could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TextError {
    /// The bytes before the first NUL are not UTF-8.
    #[error("text field is not valid UTF-8 (byte {valid_up_to})")]
    NotUtf8 {
        /// Bytes that were valid.
        valid_up_to: usize,
    },
}

/// Writes `text` into `field`, NUL-padded, cut at a character boundary if it is too long.
/// Returns the number of bytes written. Allocates nothing.
pub fn encode_text(field: &mut [u8], text: &str) -> usize {
    let mut end = text.len().min(field.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
    field[end..].fill(0);
    end
}

/// The text of `field` up to its first NUL (or its whole length), as a borrowed `str`.
pub fn decode_text(field: &[u8]) -> Result<&str, TextError> {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    core::str::from_utf8(&field[..end]).map_err(|e| TextError::NotUtf8 { valid_up_to: e.valid_up_to() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_round_trips_and_truncates_on_char_boundaries() {
        let mut f = [0xffu8; 8];
        assert_eq!(encode_text(&mut f, "pusht"), 5);
        assert_eq!(&f, b"pusht\0\0\0");
        assert_eq!(decode_text(&f), Ok("pusht"));
        // "é" is two bytes: a cut at 8 would split it.
        assert_eq!(encode_text(&mut f, "abcdefgé"), 7);
        assert_eq!(decode_text(&f), Ok("abcdefg"));
        assert_eq!(decode_text(b"full"), Ok("full"));
        assert!(matches!(decode_text(&[0x61, 0xff, 0]), Err(TextError::NotUtf8 { valid_up_to: 1 })));
    }
}
