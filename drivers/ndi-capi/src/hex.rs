//! Fixed-width hexadecimal fields, shared by commands and text replies.

const DIGITS: &[u8; 16] = b"0123456789ABCDEF";

/// Appends the low `4 * digits` bits of `value` as `digits` uppercase hex digits.
pub(crate) fn push(out: &mut Vec<u8>, value: u32, digits: u32) {
    for i in (0..digits.min(8)).rev() {
        let nibble = (value >> (4 * i)) & 0xF;
        out.push(DIGITS[nibble as usize]);
    }
}

/// The value of one hex digit (either case).
pub(crate) fn digit(byte: u8) -> Option<u8> {
    match byte {
        b'0'..=b'9' => Some(byte - b'0'),
        b'A'..=b'F' => Some(byte - b'A' + 10),
        b'a'..=b'f' => Some(byte - b'a' + 10),
        _ => None,
    }
}

/// Parses 1 to 8 hex digits (either case); `None` for anything else.
pub(crate) fn parse(field: &[u8]) -> Option<u32> {
    if field.is_empty() || field.len() > 8 {
        return None;
    }
    field
        .iter()
        .try_fold(0u32, |acc, &b| Some((acc << 4) | u32::from(digit(b)?)))
}

/// Parses exactly two hex digits.
pub(crate) fn parse_u8(field: &[u8]) -> Option<u8> {
    match field {
        [hi, lo] => Some((digit(*hi)? << 4) | digit(*lo)?),
        _ => None,
    }
}

/// Parses exactly four hex digits.
pub(crate) fn parse_u16(field: &[u8]) -> Option<u16> {
    if field.len() != 4 {
        return None;
    }
    parse(field).and_then(|v| u16::try_from(v).ok())
}

/// Parses exactly eight hex digits.
pub(crate) fn parse_u32(field: &[u8]) -> Option<u32> {
    if field.len() != 8 {
        return None;
    }
    parse(field)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_pads_and_uppercases() {
        let mut out = Vec::new();
        push(&mut out, 0xab, 4);
        push(&mut out, 0x1_2345, 4);
        push(&mut out, u32::MAX, 8);
        assert_eq!(out, b"00AB2345FFFFFFFF");
    }

    #[test]
    fn parse_fields() {
        assert_eq!(parse_u8(b"0a"), Some(0x0A));
        assert_eq!(parse_u8(b"FF"), Some(0xFF));
        assert_eq!(parse_u8(b"F"), None);
        assert_eq!(parse_u8(b"FG"), None);
        assert_eq!(parse_u16(b"BEef"), Some(0xBEEF));
        assert_eq!(parse_u16(b"BEE"), None);
        assert_eq!(parse_u32(b"FFFFFFFF"), Some(u32::MAX));
        assert_eq!(parse_u32(b"FFFFFFF"), None);
        assert_eq!(parse(b""), None);
        assert_eq!(parse(b"123456789"), None);
        assert_eq!(parse(b"+1"), None);
    }
}
