//! CRC-64 as OpenIGTLink computes it over a message body: ECMA-182, polynomial
//! `0x42F0E1EBA9EA3693`, initial value 0, not reflected, no final XOR (the reference
//! library's `igtl_util.c` `crc64()`, pyigtl's `crcmod` parameters).
//!
//! Written here rather than taken from a crate: the common CRC crates name this variant
//! differently (or default to the reflected CRC-64/XZ), the whole algorithm is a 256-entry
//! table and one line per byte, and the check values below pin it.

/// The ECMA-182 polynomial, without its leading x^64 term.
pub const POLYNOMIAL: u64 = 0x42F0_E1EB_A9EA_3693;

const TABLE: [u64; 256] = table();

const fn table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut byte = 0;
    while byte < 256 {
        let mut crc = (byte as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 {
                (crc << 1) ^ POLYNOMIAL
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

/// The CRC-64 of `data` as an OpenIGTLink header carries it.
pub fn crc64(data: &[u8]) -> u64 {
    data.iter().fold(0u64, |crc, &byte| {
        TABLE[usize::from(byte ^ (crc >> 56) as u8)] ^ (crc << 8)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bit-at-a-time definition, independent of the table.
    fn crc64_bitwise(data: &[u8]) -> u64 {
        let mut crc = 0u64;
        for &byte in data {
            crc ^= u64::from(byte) << 56;
            for _ in 0..8 {
                crc = if crc & (1 << 63) != 0 {
                    (crc << 1) ^ POLYNOMIAL
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value_of_ecma_182_is_reproduced() {
        // CRC-64/ECMA-182 check value (the CRC catalogue's "123456789").
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
    }

    #[test]
    fn table_matches_the_bitwise_definition() {
        assert_eq!(TABLE[1], POLYNOMIAL);
        let data: Vec<u8> = (0..=255u8).chain((0..=255u8).rev()).collect();
        for end in [0, 1, 7, 100, data.len()] {
            assert_eq!(crc64(&data[..end]), crc64_bitwise(&data[..end]));
        }
    }

    #[test]
    fn empty_body_has_crc_zero() {
        assert_eq!(crc64(&[]), 0);
    }
}
