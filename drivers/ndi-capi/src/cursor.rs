//! A cursor over the bytes of a binary reply (BX, BX2): little-endian fields read off its
//! front, failing instead of reading past the end.

use crate::reply::ReplyError;

/// Reads little-endian fields off the front of its bytes.
pub(crate) struct Reader<'a>(pub(crate) &'a [u8]);

impl<'a> Reader<'a> {
    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8], ReplyError> {
        let (field, rest) = self
            .0
            .split_at_checked(n)
            .ok_or(ReplyError::Malformed("reply ends inside a field"))?;
        self.0 = rest;
        Ok(field)
    }

    pub(crate) fn array<const N: usize>(&mut self) -> Result<[u8; N], ReplyError> {
        let mut field = [0; N];
        field.copy_from_slice(self.take(N)?);
        Ok(field)
    }

    pub(crate) fn u8(&mut self) -> Result<u8, ReplyError> {
        Ok(u8::from_le_bytes(self.array()?))
    }

    pub(crate) fn u16(&mut self) -> Result<u16, ReplyError> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    pub(crate) fn u32(&mut self) -> Result<u32, ReplyError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    pub(crate) fn f32(&mut self) -> Result<f32, ReplyError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    pub(crate) fn point(&mut self) -> Result<[f32; 3], ReplyError> {
        Ok([self.f32()?, self.f32()?, self.f32()?])
    }

    /// A little-endian bitfield of `count` flags in `ceil(count / 8)` bytes (`count` <= 64);
    /// bits past `count` are ignored.
    pub(crate) fn bits(&mut self, count: usize) -> Result<u64, ReplyError> {
        let bytes = self.take(count.div_ceil(8))?;
        let bits = bytes
            .iter()
            .rev()
            .fold(0u64, |acc, &b| (acc << 8) | u64::from(b));
        Ok(bits & low_bits(count))
    }

    /// The bytes must all have been read; `error` says what they belong to when not.
    pub(crate) fn end(&self, error: &'static str) -> Result<(), ReplyError> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(ReplyError::Malformed(error))
        }
    }
}

/// A mask of the `count` lowest bits (`count` <= 64).
pub(crate) fn low_bits(count: usize) -> u64 {
    u64::MAX.checked_shr(64 - count.min(64) as u32).unwrap_or(0)
}
