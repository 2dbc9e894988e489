//! The byte-level damage every fuzz test draws (a cut file, a flipped bit, an overwritten
//! byte), each at a proptest [`Index`] into the bytes; an empty file is left as it is.

use proptest::sample::Index;

/// Cut `bytes` at `i`; whether anything was there to cut (false on an empty file).
pub fn truncate(bytes: &mut Vec<u8>, i: &Index) -> bool {
    if bytes.is_empty() {
        return false;
    }
    bytes.truncate(i.index(bytes.len()));
    true
}

/// Flip bit `bit` (0..8) of the byte at `i`.
pub fn flip_bit(bytes: &mut [u8], i: &Index, bit: u8) {
    if !bytes.is_empty() {
        let k = i.index(bytes.len());
        bytes[k] ^= 1 << bit;
    }
}

/// Overwrite the byte at `i` with `value`.
pub fn set_byte(bytes: &mut [u8], i: &Index, value: u8) {
    if !bytes.is_empty() {
        let k = i.index(bytes.len());
        bytes[k] = value;
    }
}
