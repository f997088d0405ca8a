//! bzip2 decompression with the blocks decoded in parallel.
//!
//! A bzip2 stream is a header (`BZh1`..`BZh9`), blocks that each start with the 48-bit magic
//! 0x314159265359 at any bit offset, and an end marker 0x177245385090 with the stream's
//! combined CRC. Every block decodes on its own, so each is cut out of the bit stream, given a
//! header and an end marker of its own (a one-block stream's combined CRC is its block CRC)
//! and decoded on the rayon pool, a few blocks at a time and handed out in order. Streams
//! written back to back (pbzip2, lbzip2) are handled the same way. Compressed data may hold
//! the magic by chance, and a block of long runs may inflate a thousandfold: a block that does
//! not decode, or inflates past [`block_cap`], sends the rest of the file through the
//! sequential decoder, so the bytes read never depend on the split and memory stays bounded.

use std::io::Read;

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

/// The most any block may inflate to on the parallel path (a block holds at most 900 kB before
/// its run-length stage; text has few runs).
const BLOCK_CAP: usize = 2 << 20;
/// The most a block of `packed` compressed bytes may inflate to on the parallel path: text
/// inflates 3 to 10 times; what inflates far more (runs of one byte, a bomb) goes the
/// sequential way, where the reader's own bounds apply as it streams.
fn block_cap(packed: usize) -> usize {
    BLOCK_CAP.min(packed.saturating_mul(16) + (64 << 10))
}

/// Blocks decoded at once, at most.
const WAVE: usize = 4;

/// Every stream of a bzip2 file, its blocks decoded in parallel.
pub(crate) struct BlockReader {
    data: std::sync::Arc<Vec<u8>>,
    blocks: Vec<(usize, usize)>,
    next: usize,
    ready: std::collections::VecDeque<Vec<u8>>,
    pos: usize,
    delivered: u64,
    sequential: Option<(bzip2::read::MultiBzDecoder<ArcCursor>, u64)>,
}

/// The compressed bytes, shared with the sequential decoder.
pub(crate) struct ArcCursor {
    data: std::sync::Arc<Vec<u8>>,
    at: usize,
}

impl Read for ArcCursor {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let rest = &self.data[self.at..];
        let n = buf.len().min(rest.len());
        buf[..n].copy_from_slice(&rest[..n]);
        self.at += n;
        Ok(n)
    }
}

impl BlockReader {
    /// A reader of the whole compressed file `data`.
    pub(crate) fn new(data: Vec<u8>) -> Self {
        let blocks = split_blocks(&data).unwrap_or_default();
        let mut reader = BlockReader {
            data: std::sync::Arc::new(data),
            blocks,
            next: 0,
            ready: Default::default(),
            pos: 0,
            delivered: 0,
            sequential: None,
        };
        if reader.blocks.len() < 2 {
            reader.go_sequential();
        }
        reader
    }

    fn go_sequential(&mut self) {
        let cursor = ArcCursor {
            data: self.data.clone(),
            at: 0,
        };
        self.sequential = Some((bzip2::read::MultiBzDecoder::new(cursor), self.delivered));
        self.ready.clear();
    }

    /// Decode the next few blocks at once; false at the end.
    fn decode_wave(&mut self) -> bool {
        let end =
            (self.next + WAVE.min(rayon::current_num_threads().max(1))).min(self.blocks.len());
        if self.next == end {
            return false;
        }
        let data = &self.data;
        let wave: Vec<Result<Vec<u8>, Bz2Error>> = self.blocks[self.next..end]
            .par_iter()
            .map(|&(start, stop)| {
                let stream = one_block_stream(data, start, stop);
                sequential(&stream, block_cap(stream.len()))
            })
            .collect();
        self.next = end;
        if wave.iter().any(|w| w.is_err()) {
            self.go_sequential();
            return true;
        }
        self.ready.extend(wave.into_iter().flatten());
        true
    }
}

impl Read for BlockReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            if let Some((decoder, skip)) = &mut self.sequential {
                // what the parallel path handed out already is decoded again and dropped
                while *skip > 0 {
                    let mut scratch = [0u8; 1 << 14];
                    let want = scratch
                        .len()
                        .min(usize::try_from(*skip).unwrap_or(usize::MAX));
                    let n = decoder.read(&mut scratch[..want])?;
                    if n == 0 {
                        return Ok(0);
                    }
                    *skip -= n as u64;
                }
                return decoder.read(buf);
            }
            if let Some(front) = self.ready.front() {
                let n = buf.len().min(front.len() - self.pos);
                buf[..n].copy_from_slice(&front[self.pos..self.pos + n]);
                self.pos += n;
                self.delivered += n as u64;
                if self.pos == front.len() {
                    self.ready.pop_front();
                    self.pos = 0;
                }
                if n > 0 || buf.is_empty() {
                    return Ok(n);
                }
                continue;
            }
            if !self.decode_wave() {
                return Ok(0);
            }
        }
    }
}

/// Decompress with the reference decoder, every stream, stopping when the output passes
/// `limit` bytes.
fn sequential(data: &[u8], limit: usize) -> Result<Vec<u8>, Bz2Error> {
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
        if out.len() > limit {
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
    // the last mark ends the last stream: its CRC and padding must end the file (the
    // sequential decoder reports anything after it)
    match marks.last() {
        Some(&(bit, false)) if (bit + 80).div_ceil(8) == data.len() => {}
        _ => return None,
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

    fn read_all(packed: &[u8]) -> std::io::Result<Vec<u8>> {
        let mut out = Vec::new();
        BlockReader::new(packed.to_vec()).read_to_end(&mut out)?;
        Ok(out)
    }

    #[test]
    fn several_blocks_decode_in_parallel_to_the_same_bytes() {
        let plain = text(450_000);
        let packed = compress(&plain, 1); // 100 kB blocks: several of them
        let blocks = split_blocks(&packed).unwrap();
        assert!(blocks.len() >= 4, "{} blocks", blocks.len());
        assert_eq!(read_all(&packed).unwrap(), plain);
        // read in small pieces, across the blocks' ends
        let mut reader = BlockReader::new(packed);
        let (mut out, mut piece) = (Vec::new(), [0u8; 1000]);
        loop {
            let n = reader.read(&mut piece).unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&piece[..n]);
        }
        assert_eq!(out, plain);
        assert!(
            reader.sequential.is_none(),
            "the parallel path decoded every block"
        );
    }

    #[test]
    fn streams_back_to_back_are_all_read() {
        let (a, b) = (text(250_000), text(190_000));
        let mut packed = compress(&a, 1);
        packed.extend_from_slice(&compress(&b, 1));
        let mut plain = a.clone();
        plain.extend_from_slice(&b);
        assert!(split_blocks(&packed).unwrap().len() >= 4);
        assert_eq!(read_all(&packed).unwrap(), plain);
    }

    #[test]
    fn a_small_stream_and_an_empty_one_decode() {
        assert_eq!(read_all(&compress(b"3 7 19\n", 9)).unwrap(), b"3 7 19\n");
        assert_eq!(read_all(&compress(b"", 9)).unwrap(), b"");
    }

    #[test]
    fn a_block_that_inflates_past_the_cap_goes_through_the_sequential_decoder() {
        let mut plain = text(150_000);
        plain.extend(std::iter::repeat_n(b' ', 5 * BLOCK_CAP));
        plain.extend_from_slice(&text(150_000));
        let packed = compress(&plain, 1);
        assert!(split_blocks(&packed).unwrap().len() >= 3);
        let mut reader = BlockReader::new(packed.clone());
        let mut out = Vec::new();
        reader.read_to_end(&mut out).unwrap();
        assert_eq!(out, plain);
        assert!(
            reader.sequential.is_some(),
            "the long run went the sequential way"
        );
        assert_eq!(
            sequential(&packed, 1_000_000).map(|v| v.len()),
            Err(Bz2Error::TooLarge(1_000_000))
        );
    }

    #[test]
    fn corrupt_data_and_trailing_garbage_are_errors_not_panics() {
        let packed = compress(&text(300_000), 1);
        let mut flipped = packed.clone();
        flipped[packed.len() / 2] ^= 0x55;
        assert!(read_all(&flipped).is_err());
        assert!(read_all(&packed[..packed.len() / 2]).is_err());
        assert!(read_all(b"BZh9garbage").is_err());
        let mut trailing = packed.clone();
        trailing.extend_from_slice(b"junk");
        assert!(split_blocks(&trailing).is_none());
        assert!(read_all(&trailing).is_err());
    }
}
