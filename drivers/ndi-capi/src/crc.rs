//! CRC-16/ARC, the checksum of every CAPI command and reply: polynomial 0x8005 reflected
//! (0xA001), initial value 0, no final xor. The check value of `"123456789"` is 0xBB3D.

/// The reflected polynomial 0x8005.
const POLY: u16 = 0xA001;

/// The CRC of every byte value, for the byte-at-a-time update.
const TABLE: [u16; 256] = build_table();

const fn build_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut byte = 0;
    while byte < 256 {
        let mut crc = byte as u16;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ POLY
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[byte] = crc;
        byte += 1;
    }
    table
}

/// The CRC-16/ARC of `data`.
pub fn crc16(data: &[u8]) -> u16 {
    crc16_update(0, data)
}

/// Continues a CRC-16/ARC over more bytes (`crc16(a ++ b) == crc16_update(crc16(a), b)`).
pub fn crc16_update(crc: u16, data: &[u8]) -> u16 {
    data.iter().fold(crc, |crc, &byte| {
        (crc >> 8) ^ TABLE[usize::from((crc ^ u16::from(byte)) & 0xFF)]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Bit-at-a-time reference implementation.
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

        #[test]
        fn update_continues(
            a in proptest::collection::vec(any::<u8>(), 0..100),
            b in proptest::collection::vec(any::<u8>(), 0..100),
        ) {
            let mut ab = a.clone();
            ab.extend_from_slice(&b);
            prop_assert_eq!(crc16(&ab), crc16_update(crc16(&a), &b));
        }
    }
}
