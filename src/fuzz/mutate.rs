//! The stable toolchain's fuzzing: seeded random mutation of corpus inputs (bit flips, byte
//! and integer substitutions with boundary values, inserts, deletes, duplicated runs and
//! splices of two inputs), with no coverage feedback. `tests/fuzz.rs` runs it on every target
//! in CI; the coverage-guided engine is `cargo fuzz` (fuzz/README.md).

use qphil_data::rng::Rng;

/// Boundary values written over an input's bytes as integers of 1, 2, 4 or 8 bytes.
const INTERESTING: [u64; 10] = [0, 1, 0x7f, 0xff, 0x7fff, 0xffff, 0x7fff_ffff, 0xffff_ffff, u64::MAX, 1 << 40];

/// A mutation of `input` (with `other`, another corpus input, for splices), at most
/// `max_len` bytes.
pub fn mutate(input: &[u8], other: &[u8], rng: &mut Rng, max_len: usize) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = |rng: &mut Rng, len: usize| if len == 0 { 0 } else { rng.below(len) };
        match rng.below(8) {
            0 if !out.is_empty() => {
                let i = at(rng, out.len());
                out[i] ^= 1 << rng.below(8);
            }
            1 if !out.is_empty() => {
                let i = at(rng, out.len());
                out[i] = rng.next_u64() as u8;
            }
            2 => {
                let width = [1, 2, 4, 8][rng.below(4)];
                let v = INTERESTING[rng.below(INTERESTING.len())].to_le_bytes();
                if out.len() >= width {
                    let i = at(rng, out.len() - width + 1);
                    out[i..i + width].copy_from_slice(&v[..width]);
                }
            }
            3 => {
                let i = at(rng, out.len() + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                out.splice(i..i, bytes);
            }
            4 if !out.is_empty() => {
                let i = at(rng, out.len());
                let n = 1 + rng.below((out.len() - i).min(64));
                out.drain(i..i + n);
            }
            5 if !out.is_empty() => {
                let i = at(rng, out.len());
                let n = 1 + rng.below((out.len() - i).min(64));
                let run = out[i..i + n].to_vec();
                let j = at(rng, out.len() + 1);
                out.splice(j..j, run);
            }
            6 if !other.is_empty() => {
                let i = at(rng, out.len() + 1);
                let j = at(rng, other.len());
                out.truncate(i);
                out.extend_from_slice(&other[j..]);
            }
            _ if !out.is_empty() => {
                let i = at(rng, out.len());
                out.truncate(i);
            }
            _ => out.push(rng.next_u64() as u8),
        }
    }
    out.truncate(max_len);
    out
}
