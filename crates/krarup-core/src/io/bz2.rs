//! bzip2 decompression, block-parallel and bounded.
//!
//! A bzip2 stream is a header (`BZh1`..`BZh9`), blocks that each start with the 48-bit magic
//! 0x314159265359 at any bit offset, and an end marker 0x177245385090 with the stream's
//! combined CRC. Every block decodes on its own, so each is cut out of the bit stream, given a
//! header and an end marker of its own (a one-block stream's combined CRC is its block CRC)
//! and decoded on the rayon pool. Streams written back to back (pbzip2, lbzip2) are handled the
//! same way. Compressed data may contain the magic by chance; a block that does not decode is
//! then decoded again sequentially, so the result never depends on the split.

use std::io::Read;
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

const BLOCK_MAGIC: u64 = 0x3141_5926_5359;
const END_MAGIC: u64 = 0x1772_4538_5090;
const MASK48: u64 = (1 << 48) - 1;

/// Why decompression stopped.
#[derive(Debug, PartialEq)]
pub(crate) enum Bz2Error {
    /// The data are not valid bzip2.
    Corrupt(String),
    /// The output grew past the limit given.
    TooLarge(usize),
}

impl std::fmt::Display for Bz2Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Bz2Error::Corrupt(why) => write!(f, "{why}"),
            Bz2Error::TooLarge(limit) => write!(f, "it inflates to more than {limit} bytes"),
        }
    }
}

/// Decompress every stream of `data`, refusing output beyond `limit` bytes. Memory stays
/// within the limit plus a chunk per thread, however much the data would inflate.
pub(crate) fn decompress(data: &[u8], limit: usize) -> Result<Vec<u8>, Bz2Error> {
    let blocks = match split_blocks(data) {
        Some(b) if b.len() > 1 => b,
        _ => return sequential(data, limit, &AtomicUsize::new(0)),
    };
    let produced = AtomicUsize::new(0);
    let parts: Vec<Result<Vec<u8>, Bz2Error>> = blocks
        .par_iter()
        .map(|&(start, end)| sequential(&one_block_stream(data, start, end), limit, &produced))
        .collect();
    let mut out = Vec::with_capacity(produced.load(Ordering::Relaxed).min(limit));
    for part in parts {
        match part {
            Ok(p) => out.extend_from_slice(&p),
            // a false magic (or real corruption): the sequential decoder decides
            Err(Bz2Error::Corrupt(_)) => return sequential(data, limit, &AtomicUsize::new(0)),
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// Decompress with the reference decoder, every stream, counting the bytes into `produced`
/// (shared by the blocks decoded at once) and stopping when it passes `limit`.
fn sequential(data: &[u8], limit: usize, produced: &AtomicUsize) -> Result<Vec<u8>, Bz2Error> {
    const CHUNK: usize = 1 << 16;
    let mut out = Vec::new();
    let mut reader = bzip2::read::MultiBzDecoder::new(data);
    loop {
        let len = out.len();
        out.resize(len + CHUNK, 0);
        let n = reader
            .read(&mut out[len..])
            .map_err(|e| Bz2Error::Corrupt(e.to_string()))?;
        out.truncate(len + n);
        if n == 0 {
            return Ok(out);
        }
        if produced.fetch_add(n, Ordering::Relaxed) + n > limit {
            return Err(Bz2Error::TooLarge(limit));
        }
    }
}

/// The bit ranges of the blocks: from a block magic to the next block or end magic. None when
/// the data do not start like a bzip2 stream or the last mark is not an end.
fn split_blocks(data: &[u8]) -> Option<Vec<(usize, usize)>> {
    if data.len() < 10 || &data[..3] != b"BZh" {
        return None;
    }
    const CHUNK: usize = 1 << 16;
    let bits = data.len() * 8;
    let mut marks: Vec<(usize, bool)> = (0..data.len().div_ceil(CHUNK))
        .into_par_iter()
        .flat_map_iter(|c| {
            let mut found = Vec::new();
            for j in c * CHUNK..((c + 1) * CHUNK).min(data.len()) {
                let w = load_u64(data, j);
                for s in 0..8 {
                    let bit = 8 * j + s;
                    if bit < 32 || bit + 48 > bits {
                        continue;
                    }
                    let v = (w >> (16 - s)) & MASK48;
                    if v == BLOCK_MAGIC || v == END_MAGIC {
                        found.push((bit, v == BLOCK_MAGIC));
                    }
                }
            }
            found
        })
        .collect();
    marks.sort_unstable();
    if marks.last().is_none_or(|m| m.1) {
        return None;
    }
    Some(
        marks
            .windows(2)
            .filter(|pair| pair[0].1)
            .map(|pair| (pair[0].0, pair[1].0))
            .collect(),
    )
}

/// Eight bytes from `j`, big-endian, zeros past the end.
fn load_u64(data: &[u8], j: usize) -> u64 {
    match data.get(j..j + 8) {
        Some(b) => {
            let mut a = [0u8; 8];
            a.copy_from_slice(b);
            u64::from_be_bytes(a)
        }
        None => {
            let mut a = [0u8; 8];
            let tail = &data[j.min(data.len())..];
            a[..tail.len()].copy_from_slice(tail);
            u64::from_be_bytes(a)
        }
    }
}

/// `n <= 56` bits of `data` from bit `start`, most significant first (zeros past the end).
fn read_bits(data: &[u8], start: usize, n: usize) -> u64 {
    let w = load_u64(data, start / 8);
    (w >> (64 - n - start % 8)) & ((1u64 << n) - 1)
}

/// A stream of one block: header, the bits `[start, end)`, an end marker and the block CRC.
fn one_block_stream(data: &[u8], start: usize, end: usize) -> Vec<u8> {
    let mut w = BitWriter::default();
    w.bytes.extend_from_slice(b"BZh9"); // the largest block size holds any block
    let mut bit = start;
    while bit < end {
        let n = (end - bit).min(48);
        w.push(read_bits(data, bit, n), n);
        bit += n;
    }
    let crc = read_bits(data, start + 48, 32);
    w.push(END_MAGIC, 48);
    w.push(crc, 32);
    w.finish()
}

#[derive(Default)]
struct BitWriter {
    bytes: Vec<u8>,
    acc: u64,
    n: usize,
}

impl BitWriter {
    fn push(&mut self, value: u64, bits: usize) {
        for k in (0..bits).rev() {
            self.acc = (self.acc << 1) | ((value >> k) & 1);
            self.n += 1;
            if self.n == 8 {
                self.bytes.push(self.acc as u8);
                self.acc = 0;
                self.n = 0;
            }
        }
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.bytes.push((self.acc << (8 - self.n)) as u8);
        }
        self.bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn compress(data: &[u8], level: u32) -> Vec<u8> {
        let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::new(level));
        e.write_all(data).unwrap();
        e.finish().unwrap()
    }

    /// Text that does not compress much, so that it spans several blocks.
    fn text(len: usize) -> Vec<u8> {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut out = Vec::with_capacity(len + 32);
        while out.len() < len {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            out.extend_from_slice(format!("{} {:.6e}\n", x % 1000, x as f64 / 7.0).as_bytes());
        }
        out
    }

    #[test]
    fn several_blocks_decode_in_parallel_to_the_same_bytes() {
        let plain = text(450_000);
        let packed = compress(&plain, 1); // 100 kB blocks: several of them
        let blocks = split_blocks(&packed).unwrap();
        assert!(blocks.len() >= 4, "{} blocks", blocks.len());
        assert_eq!(decompress(&packed, usize::MAX).unwrap(), plain);
    }

    #[test]
    fn streams_back_to_back_are_all_read() {
        let (a, b) = (text(150_000), text(90_000));
        let mut packed = compress(&a, 1);
        packed.extend_from_slice(&compress(&b, 9));
        let mut plain = a.clone();
        plain.extend_from_slice(&b);
        assert_eq!(decompress(&packed, usize::MAX).unwrap(), plain);
        assert_eq!(
            sequential(&packed, usize::MAX, &AtomicUsize::new(0)).unwrap(),
            plain
        );
    }

    #[test]
    fn a_small_stream_and_an_empty_one_decode() {
        assert_eq!(
            decompress(&compress(b"3 7 19\n", 9), 100).unwrap(),
            b"3 7 19\n"
        );
        assert_eq!(decompress(&compress(b"", 9), 100).unwrap(), b"");
    }

    #[test]
    fn output_past_the_limit_is_refused_without_being_held() {
        let packed = compress(&vec![b' '; 5_000_000], 9);
        assert!(packed.len() < 10_000);
        assert_eq!(
            decompress(&packed, 1_000_000),
            Err(Bz2Error::TooLarge(1_000_000))
        );
        assert_eq!(decompress(&packed, 5_000_000).unwrap().len(), 5_000_000);
    }

    #[test]
    fn corrupt_data_is_an_error_not_a_panic() {
        let mut packed = compress(&text(300_000), 1);
        let middle = packed.len() / 2;
        packed[middle] ^= 0x55;
        assert!(matches!(
            decompress(&packed, usize::MAX),
            Err(Bz2Error::Corrupt(_))
        ));
        packed.truncate(middle);
        assert!(matches!(
            decompress(&packed, usize::MAX),
            Err(Bz2Error::Corrupt(_))
        ));
        assert!(matches!(
            decompress(b"BZh9garbage", 100),
            Err(Bz2Error::Corrupt(_))
        ));
    }
}
