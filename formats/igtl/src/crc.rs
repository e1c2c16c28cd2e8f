//! CRC-64/ECMA-182, the checksum OpenIGTLink puts in every header over the message body:
//! polynomial 0x42F0E1EBA9EA3693, initial value 0, not reflected, no final xor. The check
//! value of `"123456789"` is 0x6C40DF5F0B497347.

/// The ECMA-182 polynomial (not reflected).
const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

/// The CRC of every byte value in the top byte, for the byte-at-a-time update.
const TABLE: [u64; 256] = build_table();

const fn build_table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut byte = 0;
    while byte < 256 {
        let mut crc = (byte as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 {
                (crc << 1) ^ POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[byte] = crc;
        byte += 1;
    }
    table
}

/// The CRC-64/ECMA-182 of `data`, as an OpenIGTLink header carries it.
///
/// ```
/// assert_eq!(posebus_igtl::crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
/// ```
pub fn crc64(data: &[u8]) -> u64 {
    crc64_update(0, data)
}

/// Continues a CRC-64/ECMA-182 over more bytes (`crc64(a ++ b) == crc64_update(crc64(a), b)`),
/// so a body written in pieces (image header, borrowed pixels, metadata) needs no copy.
pub fn crc64_update(crc: u64, data: &[u8]) -> u64 {
    data.iter().fold(crc, |crc, &byte| {
        (crc << 8) ^ TABLE[usize::from((crc >> 56) as u8 ^ byte)]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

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
