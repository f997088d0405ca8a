//! BAL files ("Bundle Adjustment in the Large"): plain text or bzip2. The header gives the
//! counts; then one line per observation (camera, point, x, y); then the nine parameters of
//! each camera and the three coordinates of each point, whitespace separated.

use std::collections::HashSet;
use std::hash::{BuildHasherDefault, Hasher};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::mpsc;

use super::table::{open_regular, InputError};
use crate::geometry::BalParams;
use crate::robust::Options;

/// A BAL problem.
#[derive(Debug, Clone, PartialEq)]
pub struct BalProblem {
    /// The file it was read from.
    pub path: PathBuf,
    /// Camera parameters [w (angle-axis), t, f, k1, k2].
    pub cameras: Vec<BalParams>,
    /// Point coordinates.
    pub points: Vec<[f64; 3]>,
    /// Observations: camera, point, pixel coordinates (BAL's sign convention).
    pub observations: Vec<(u32, u32, [f64; 2])>,
}

/// Text is parsed in chunks of about this size, each ending after a whitespace byte.
const CHUNK: usize = 1 << 18;
/// The longest number or index taken (the shortest text of any double has 24 characters).
const MAX_TOKEN: usize = 200;
/// The most bytes of text a number may take on average, whitespace included; with
/// [`SLACK`], what a file may hold for the numbers read so far. Keeps memory and time
/// proportional to the content when a small `.bz2` inflates to gigabytes of blanks.
const MAX_BYTES_PER_NUMBER: u64 = 128;
const SLACK: u64 = 1 << 16;

/// Decompressed chunks in flight between the decompressing thread and the parser.
const CHUNKS_IN_FLIGHT: usize = 4;

/// Reads text in chunks that end after a whitespace byte (or at the end of the text), so
/// that no token is split between two chunks.
struct Chunker<R> {
    reader: R,
    /// The size of the next chunk (more than twice [`MAX_TOKEN`]).
    size: usize,
    /// The start of a token that the last chunk cut.
    carry: Vec<u8>,
}

impl<R: Read> Chunker<R> {
    /// The next chunk, filled into `buf`; `None` at the end.
    fn next(&mut self, mut buf: Vec<u8>) -> std::io::Result<Option<Vec<u8>>> {
        buf.clear();
        buf.append(&mut self.carry);
        let want = self.size.saturating_sub(buf.len()).max(self.size / 2);
        buf.reserve(want);
        // `read_to_end` fills the reserved bytes without zeroing them first.
        let n = (&mut self.reader).take(want as u64).read_to_end(&mut buf)?;
        if buf.is_empty() {
            return Ok(None);
        }
        if n == want {
            // Small files get small buffers; large ones up to [`CHUNK`].
            self.size = (2 * self.size).min(CHUNK);
            // A chunk without whitespace is one token too long to be a number: the parser
            // refuses it, so it may be handed on whole.
            if let Some(i) = buf.iter().rposition(u8::is_ascii_whitespace) {
                self.carry.extend_from_slice(&buf[i + 1..]);
                buf.truncate(i + 1);
            }
        }
        Ok(Some(buf))
    }
}

/// Where the chunks come from: the file itself, or a thread that decompresses it.
enum Source {
    Plain(Chunker<std::fs::File>),
    Thread {
        chunks: mpsc::Receiver<std::io::Result<Vec<u8>>>,
        spare: mpsc::SyncSender<Vec<u8>>,
    },
}

impl Source {
    fn next(&mut self, used: Vec<u8>) -> std::io::Result<Option<Vec<u8>>> {
        match self {
            Source::Plain(c) => c.next(used),
            Source::Thread { chunks, spare } => {
                // Hand the used buffer back; if the decompressor has enough, drop it.
                let _ = spare.try_send(used);
                match chunks.recv() {
                    Ok(Ok(c)) if !c.is_empty() => Ok(Some(c)),
                    Ok(Ok(_)) | Err(_) => Ok(None),
                    Ok(Err(e)) => Err(e),
                }
            }
        }
    }
}

/// Decompress `file` chunk by chunk into `chunks` until the end, an error, or the parser
/// has hung up.
fn decompress(
    mut file: std::fs::File,
    chunks: mpsc::SyncSender<std::io::Result<Vec<u8>>>,
    spare: mpsc::Receiver<Vec<u8>>,
) {
    // the compressed file whole (a regular file, read up to its size), its blocks in parallel
    let mut packed = Vec::new();
    if let Err(e) = file.read_to_end(&mut packed) {
        let _ = chunks.send(Err(e));
        return;
    }
    let mut chunker = Chunker {
        reader: super::bz2::BlockReader::new(packed),
        size: 16 * MAX_TOKEN,
        carry: Vec::new(),
    };
    loop {
        let buf = spare.try_recv().unwrap_or_default();
        // An empty chunk says the end.
        let (next, end) = match chunker.next(buf) {
            Ok(Some(c)) => (Ok(c), false),
            Ok(None) => (Ok(Vec::new()), true),
            Err(e) => (Err(e), true),
        };
        if chunks.send(next).is_err() || end {
            return;
        }
    }
}

/// A hasher for pairs of indices (the default one is several times slower and its
/// protection against chosen collisions is not needed for counting duplicates).
#[derive(Default)]
struct PairHasher(u64);

impl Hasher for PairHasher {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }

    fn write_u32(&mut self, v: u32) {
        self.write_u64(u64::from(v));
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(29) ^ v).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

struct Tokens<'a> {
    path: &'a Path,
    /// Whether the text is the decompressed content of a `.bz2` (for messages).
    compressed: bool,
    source: Source,
    /// The current chunk as text: a chunk ends after a whitespace byte, so never inside a
    /// character; one that is not UTF-8 has its bad bytes replaced (they are in no number).
    chunk: String,
    pos: usize,
    /// Bytes of the chunks before this one.
    before: u64,
    /// Tokens read so far.
    tokens: u64,
    line: usize,
    ended: bool,
}

impl Tokens<'_> {
    fn err(&self, line: usize, what: &str, message: impl Into<String>) -> InputError {
        InputError::new(self.path, Some(line), Some(what), message)
    }

    /// Move on to the next chunk; false at the end of the text.
    fn refill(&mut self, what: &str) -> Result<bool, InputError> {
        if self.ended {
            return Ok(false);
        }
        self.before += self.chunk.len() as u64;
        if self.before > self.tokens * MAX_BYTES_PER_NUMBER + SLACK {
            let text = if self.compressed {
                "decompressed text"
            } else {
                "text"
            };
            return Err(self.err(
                self.line,
                what,
                format!(
                    "{} bytes of {text} hold only {} numbers (at most {MAX_BYTES_PER_NUMBER} bytes a number are allowed): this is not a BAL file",
                    self.before, self.tokens
                ),
            ));
        }
        let used = std::mem::take(&mut self.chunk).into_bytes();
        match self.source.next(used) {
            Ok(Some(c)) => {
                // Checked once a chunk, not once a word.
                self.chunk = String::from_utf8(c)
                    .unwrap_or_else(|e| String::from_utf8_lossy(e.as_bytes()).into_owned());
                self.pos = 0;
                Ok(true)
            }
            Ok(None) => {
                self.ended = true;
                Ok(false)
            }
            Err(e) => {
                let what_failed = if self.compressed {
                    "cannot decompress the bzip2 file"
                } else {
                    "cannot read the file"
                };
                Err(self.err(self.line, what, format!("{what_failed}: {e}")))
            }
        }
    }

    /// The next token and its line.
    fn next(&mut self, what: &str) -> Result<(std::ops::Range<usize>, usize), InputError> {
        self.next_or_end(what)?
            .ok_or_else(|| self.err(self.line, what, "the file ends early"))
    }

    /// The next token and its line, or `None` at the end of the text.
    fn next_or_end(
        &mut self,
        what: &str,
    ) -> Result<Option<(std::ops::Range<usize>, usize)>, InputError> {
        // Plain loops: the tokenizer is most of the parsing time.
        loop {
            let (bytes, mut pos, mut line) = (self.chunk.as_bytes(), self.pos, self.line);
            while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                line += usize::from(bytes[pos] == b'\n');
                pos += 1;
            }
            (self.pos, self.line) = (pos, line);
            if pos < bytes.len() {
                break;
            }
            if !self.refill(what)? {
                return Ok(None);
            }
        }
        let (bytes, start) = (self.chunk.as_bytes(), self.pos);
        let mut pos = start;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        self.pos = pos;
        let len = pos - start;
        self.tokens += 1;
        if len > MAX_TOKEN {
            return Err(self.err(
                self.line,
                what,
                format!("a word of more than {MAX_TOKEN} characters is not a number"),
            ));
        }
        Ok(Some((start..self.pos, self.line)))
    }

    fn text(&self, token: std::ops::Range<usize>) -> &str {
        &self.chunk[token]
    }

    fn number(&mut self, what: &str) -> Result<f64, InputError> {
        let (tok, line) = self.next(what)?;
        match self.chunk[tok.clone()].parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.err(
                line,
                what,
                format!("'{}' is not a finite number", self.text(tok)),
            )),
        }
    }

    fn index(&mut self, what: &str, limit: usize) -> Result<u32, InputError> {
        let (tok, line) = self.next(what)?;
        match self.chunk[tok.clone()].parse::<u64>() {
            Ok(v) if v < limit as u64 => Ok(v as u32),
            Ok(v) => Err(self.err(
                line,
                what,
                format!("index {v} is out of range (there are {limit})"),
            )),
            _ => Err(self.err(line, what, format!("'{}' is not an index", self.text(tok)))),
        }
    }
}

/// Read a BAL file (`.bz2` is decompressed, every stream of it, on a second thread while the
/// text is parsed). Memory stays proportional to the content: nothing is reserved for more
/// items than the file's bytes can hold, and text that holds less than one number per 128
/// bytes is refused as it is read.
pub fn read_bal(path: &Path) -> Result<BalProblem, InputError> {
    let (file, size) = open_regular(path, "the file")?;
    let compressed = path.extension().is_some_and(|e| e == "bz2");
    // bzip2 makes BAL text 3 to 5 times smaller: a guess for the first reservations only.
    let bytes = if compressed {
        size.saturating_mul(8)
    } else {
        size
    };
    if !compressed {
        let size = usize::try_from(size)
            .unwrap_or(CHUNK)
            .clamp(16 * MAX_TOKEN, CHUNK);
        let source = Source::Plain(Chunker {
            reader: file,
            size,
            carry: Vec::new(),
        });
        return parse(path, false, source, bytes);
    }
    std::thread::scope(|scope| {
        let (chunk_tx, chunks) = mpsc::sync_channel(CHUNKS_IN_FLIGHT);
        let (spare, spare_rx) = mpsc::sync_channel(CHUNKS_IN_FLIGHT);
        scope.spawn(move || decompress(file, chunk_tx, spare_rx));
        // The parser owns the receiving ends: returning (early, on an error) hangs up, and
        // the decompressing thread stops at its next chunk.
        parse(path, true, Source::Thread { chunks, spare }, bytes)
    })
}

fn parse(
    path: &Path,
    compressed: bool,
    source: Source,
    bytes: u64,
) -> Result<BalProblem, InputError> {
    let mut t = Tokens {
        path,
        compressed,
        source,
        chunk: String::new(),
        pos: 0,
        before: 0,
        tokens: 0,
        line: 1,
        ended: false,
    };
    // A byte order mark, as the CSV reader accepts it.
    if t.refill("num_cameras")? && t.chunk.starts_with('\u{feff}') {
        t.pos = 3;
    }
    let counts = [
        t.index("num_cameras", u32::MAX as usize)?,
        t.index("num_points", u32::MAX as usize)?,
        t.index("num_observations", u32::MAX as usize)?,
    ];
    let (nc, np, no) = (counts[0] as usize, counts[1] as usize, counts[2] as usize);
    // No reservation beyond what the bytes can hold: a number takes 2 bytes at least.
    let fits = |numbers: u64| usize::try_from(bytes / (2 * numbers)).unwrap_or(usize::MAX);
    let mut observations = Vec::with_capacity(no.min(fits(4)));
    let mut seen: HashSet<(u32, u32), BuildHasherDefault<PairHasher>> =
        HashSet::with_capacity_and_hasher(no.min(fits(4)), Default::default());
    for _ in 0..no {
        let c = t.index("camera_index", nc)?;
        let line = t.line;
        let p = t.index("point_index", np)?;
        let xy = [t.number("x")?, t.number("y")?];
        if !seen.insert((c, p)) {
            return Err(InputError::new(
                path,
                Some(line),
                Some("point_index"),
                format!("point {p} is observed twice by camera {c}"),
            ));
        }
        observations.push((c, p, xy));
    }
    drop(seen);
    let mut cameras = Vec::with_capacity(nc.min(fits(9)));
    for _ in 0..nc {
        let mut c = [0.0; 9];
        for (k, v) in c.iter_mut().enumerate() {
            *v = t.number(["w1", "w2", "w3", "t1", "t2", "t3", "f", "k1", "k2"][k])?;
        }
        cameras.push(c);
    }
    let mut points = Vec::with_capacity(np.min(fits(3)));
    for _ in 0..np {
        points.push([t.number("X")?, t.number("Y")?, t.number("Z")?]);
    }
    if let Some((tok, line)) = t.next_or_end("end")? {
        return Err(InputError::new(
            path,
            Some(line),
            None,
            format!("unexpected '{}' after the last point", t.text(tok)),
        ));
    }
    Ok(BalProblem {
        path: path.to_path_buf(),
        cameras,
        points,
        observations,
    })
}

/// The BAL text of a problem (for `--export`).
pub fn bal_text(problem: &BalProblem) -> String {
    use std::fmt::Write as _;
    let mut s =
        String::with_capacity(64 * (problem.observations.len() + problem.cameras.len() * 9));
    let _ = writeln!(
        s,
        "{} {} {}",
        problem.cameras.len(),
        problem.points.len(),
        problem.observations.len()
    );
    for (c, p, xy) in &problem.observations {
        let _ = writeln!(s, "{c} {p} {:e} {:e}", xy[0], xy[1]);
    }
    for c in &problem.cameras {
        for v in c {
            let _ = writeln!(s, "{v:e}");
        }
    }
    for p in &problem.points {
        for v in p {
            let _ = writeln!(s, "{v:e}");
        }
    }
    s
}

/// Write the adjusted problem as a BAL text file (whole or not at all; never over the input).
pub fn write_bal(path: &Path, problem: &BalProblem) -> Result<(), String> {
    if path
        .canonicalize()
        .ok()
        .is_some_and(|p| problem.path.canonicalize().ok() == Some(p))
    {
        return Err(format!(
            "refusing to overwrite the input file {}",
            path.display()
        ));
    }
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    super::results::write_all(
        dir,
        &[(name.as_str(), bal_text(problem))],
        std::slice::from_ref(&problem.path),
    )
    .map(|_| ())
}

/// The options a BAL problem starts from. The Danish schedule keeps the method's 3 least-squares
/// iterations: run to convergence from poor starting values, least squares fits the gross errors
/// and its weights then flag more good observations (benchmarks/bal_planted.py), while the
/// reweighting steps go on converging the estimate. Plain least squares gets up to 100 damped
/// iterations, and far points whose depth hardly matters keep moving after the cost has
/// settled, so a step that lowers the cost by less than 1e-6 (relative) also counts as
/// converged. The reweighting phases solve their steps inexactly (relative residual 0.1): their
/// weights change with every step anyway.
pub fn bal_options() -> Options {
    Options {
        ls_max_iterations: 100,
        function_tolerance: 1e-6,
        reweighting_tolerance: 0.1,
        ..Options::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("krarup-bal-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("p.txt");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_and_writes_back_the_same_problem() {
        let text = "1 1 1\n0 0 -1.5e+01 2.5\n0\n0\n0\n0\n0\n-5\n500\n0\n0\n1\n2\n3\n";
        let p = write("rt", text);
        let b = read_bal(&p).unwrap();
        assert_eq!(b.observations, vec![(0, 0, [-15.0, 2.5])]);
        assert_eq!(b.cameras[0][6], 500.0);
        let again = write("rt2", &bal_text(&b));
        let c = read_bal(&again).unwrap();
        assert_eq!(b.cameras, c.cameras);
        assert_eq!(b.points, c.points);
        assert_eq!(b.observations, c.observations);
    }

    #[test]
    fn errors_name_the_line() {
        let p = write("bad", "1 1 1\n0 3 1 2\n");
        let e = read_bal(&p).unwrap_err();
        assert_eq!(e.line, Some(2));
        assert!(e.message.contains("out of range"), "{e}");
        let p = write("short", "1 1 1\n0 0 1 x\n");
        let e = read_bal(&p).unwrap_err();
        assert_eq!((e.line, e.field.as_deref()), (Some(2), Some("y")));
        let p = write("early", "1 1 1\n0 0 1 2\n0 0 0\n");
        assert!(read_bal(&p).unwrap_err().message.contains("ends early"));
    }
}
