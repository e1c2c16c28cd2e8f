//! CRC-64/ECMA-182, the checksum OpenIGTLink puts in every header over the message body:
//! polynomial 0x42F0E1EBA9EA3693, initial value 0, not reflected, no final xor. The check
//! value of `"123456789"` is 0x6C40DF5F0B497347.

use crc::{CRC_64_ECMA_182, Crc};

/// CRC-64/ECMA-182, table-driven (the `crc` crate's catalog entry).
const ECMA_182: Crc<u64> = Crc::<u64>::new(&CRC_64_ECMA_182);

/// The CRC-64/ECMA-182 of `data`, as an OpenIGTLink header carries it.
///
/// ```
/// assert_eq!(posebus_igtl::crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
/// ```
pub fn crc64(data: &[u8]) -> u64 {
    ECMA_182.checksum(data)
}

/// Continues a CRC-64/ECMA-182 over more bytes (`crc64(a ++ b) == crc64_update(crc64(a), b)`),
/// so a body written in pieces (image header, borrowed pixels, metadata) needs no copy.
pub fn crc64_update(crc: u64, data: &[u8]) -> u64 {
    // No final xor and no reflection: a finished CRC is the register itself.
    let mut digest = ECMA_182.digest_with_initial(crc);
    digest.update(data);
    digest.finalize()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The ECMA-182 polynomial (not reflected).
    const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

    /// Bit-at-a-time reference implementation, straight from the definition.
    fn crc64_bitwise(data: &[u8]) -> u64 {
        let mut crc = 0u64;
        for &byte in data {
            crc ^= u64::from(byte) << 56;
            for _ in 0..8 {
                crc = if crc & (1 << 63) != 0 {
                    (crc << 1) ^ POLY
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value() {
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64_bitwise(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
    }

    proptest! {
        #[test]
        fn table_matches_bitwise(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            prop_assert_eq!(crc64(&data), crc64_bitwise(&data));
        }

        #[test]
        fn update_concatenates(a in proptest::collection::vec(any::<u8>(), 0..100),
                               b in proptest::collection::vec(any::<u8>(), 0..100)) {
            let whole: Vec<u8> = a.iter().chain(&b).copied().collect();
            prop_assert_eq!(crc64_update(crc64(&a), &b), crc64(&whole));
        }
    }
}
