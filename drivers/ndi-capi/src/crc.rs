//! CRC-16/ARC, the checksum of every CAPI command and reply: polynomial 0x8005 reflected
//! (0xA001), initial value 0, no final xor. The check value of `"123456789"` is 0xBB3D.

use crc::{CRC_16_ARC, Crc};

/// CRC-16/ARC, table-driven (the `crc` crate's catalog entry).
const ARC: Crc<u16> = Crc::<u16>::new(&CRC_16_ARC);

/// The CRC-16/ARC of `data`.
pub fn crc16(data: &[u8]) -> u16 {
    ARC.checksum(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The reflected polynomial 0x8005.
    const POLY: u16 = 0xA001;

    /// Bit-at-a-time reference implementation, straight from the definition.
    fn crc16_bitwise(data: &[u8]) -> u16 {
        let mut crc = 0u16;
        for &byte in data {
            crc ^= u16::from(byte);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ POLY
                } else {
                    crc >> 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value() {
        assert_eq!(crc16(b"123456789"), 0xBB3D);
    }

    #[test]
    fn empty_is_zero() {
        assert_eq!(crc16(b""), 0);
    }

    #[test]
    fn capi_vectors() {
        assert_eq!(crc16(b"INIT:"), 0xE3A5);
        assert_eq!(crc16(b"OKAY"), 0xA896);
        assert_eq!(crc16(b"RESET"), 0xBE6F);
        assert_eq!(crc16(b"VER:0"), 0x65EE);
        assert_eq!(crc16(b"TSTART:"), 0x5423);
        assert_eq!(crc16(b"TSTOP:"), 0x2C14);
    }

    #[test]
    fn table_matches_bitwise() {
        for byte in 0..=255u8 {
            assert_eq!(crc16(&[byte]), crc16_bitwise(&[byte]));
        }
    }

    proptest! {
        #[test]
        fn matches_bitwise(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            prop_assert_eq!(crc16(&data), crc16_bitwise(&data));
        }

        #[test]
        fn residue_of_appended_crc_is_zero(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut framed = data.clone();
            framed.extend_from_slice(&crc16(&data).to_le_bytes());
            prop_assert_eq!(crc16(&framed), 0);
        }
    }
}
