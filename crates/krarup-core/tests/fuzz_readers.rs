//! A bounded fuzz run of every reader, and the hostile inputs of issue 17, item 1.
//!
//! Each reader (BAL text, BAL `.bz2`, COLMAP text and binary, the project format) reads
//! deterministic mutations of a seed corpus: the BAL files of `tests/data`, a small COLMAP model
//! written by the crate's own writers, the demo project `python/krarup/examples/demo` and a
//! small project with every optional table. Every input is written to a temporary file and
//! read through the public functions, and must come back (Ok or an `InputError`, never a
//! panic) within [`TIME_LIMIT`] (a watchdog thread ends the run otherwise), having allocated
//! at its peak no more than a fixed multiple of the input's size plus a constant ([`Bound`]):
//! a counting global allocator of this test binary tracks the bytes held. The values of every
//! BAL text that reads are checked bit for bit against `str::parse` of its words.
//!
//! `KRARUP_FUZZ_ITERATIONS` sets the mutations per reader (default [`DEFAULT_ITERATIONS`]) and
//! `KRARUP_FUZZ_SEED` the seed of the generator, for longer runs (`KRARUP_FUZZ_VERBOSE=1`
//! prints every refusal), e.g.
//! `KRARUP_FUZZ_ITERATIONS=200000 KRARUP_FUZZ_SEED=7 cargo test --release -p krarup-core
//! --test fuzz_readers`. A failure prints the reader, the iteration and the path of the
//! input, which is left in place.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use krarup_core::geometry::CameraModel;
use krarup_core::io::{
    read_project_files, write_colmap, ColmapCamera, ColmapFormat, ColmapImage, ColmapModel,
    ColmapPoint2D, ColmapPoint3D,
};
use krarup_core::{read_bal, read_colmap, read_project, InputError};

// ---------------------------------------------------------------------------------------------
// Allocation counting

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn held(n: usize) {
    let now = CURRENT.fetch_add(n, Ordering::Relaxed) + n;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

// SAFETY: every call is passed on to the system allocator unchanged; only counters are kept.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        if !p.is_null() {
            held(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        if !p.is_null() {
            held(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout);
        CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = System.realloc(ptr, layout, new_size);
        if !p.is_null() {
            // Old and new block may both be held while the bytes are copied.
            held(new_size);
            CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The tests of this binary take turns: the counters are global.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

// ---------------------------------------------------------------------------------------------
// Limits

/// Mutations per reader unless `KRARUP_FUZZ_ITERATIONS` says otherwise.
const DEFAULT_ITERATIONS: usize = 1500;
/// The longest one read may take (it is far more than any takes: a hang, not speed, fails).
const TIME_LIMIT: Duration = Duration::from_secs(20);
/// The most a read may allocate at its peak: `per_byte` times the bytes of its input (the
/// decompressed text for `.bz2`) plus `constant` bytes.
#[derive(Clone, Copy)]
struct Bound {
    per_byte: usize,
    constant: usize,
}

/// BAL and COLMAP: the values (24 bytes for an observation of 8 bytes or more), the
/// duplicate check and the reading buffers.
const READER_BOUND: Bound = Bound {
    per_byte: 8,
    constant: 256 << 10,
};
/// `.bz2`: and the bzip2 decoder's tables (up to 3.6 MB for blocks of 900 kB), the chunks in
/// flight between the threads.
const BZ2_BOUND: Bound = Bound {
    per_byte: 8,
    constant: 8 << 20,
};
/// Projects: the text, the csv and TOML readers' records and buffers, the block.
const PROJECT_BOUND: Bound = Bound {
    per_byte: 32,
    constant: 256 << 10,
};

fn iterations() -> usize {
    std::env::var("KRARUP_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_ITERATIONS)
}

/// `KRARUP_FUZZ_VERBOSE=1`: print every refusal.
fn verbose() -> bool {
    std::env::var_os("KRARUP_FUZZ_VERBOSE").is_some()
}

fn seed() -> u64 {
    std::env::var("KRARUP_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(17)
}

/// What a read gave: Ok, or the message of the error it returned.
type Outcome = Result<(), String>;

/// The read in progress and when it started, for the watchdog.
static RUNNING: Mutex<Option<(String, Instant)>> = Mutex::new(None);

/// A thread that ends the process when a read runs past [`TIME_LIMIT`]: a read that hangs
/// (a FIFO opened, an endless loop) cannot be stopped, and would hang the test run.
fn watchdog() {
    static STARTED: OnceLock<()> = OnceLock::new();
    STARTED.get_or_init(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(Duration::from_millis(100));
            let running = RUNNING.lock().unwrap_or_else(|e| e.into_inner());
            if let Some((what, start)) = running.as_ref() {
                if start.elapsed() > TIME_LIMIT {
                    eprintln!("{what}: no answer within {TIME_LIMIT:?}");
                    std::process::abort();
                }
            }
        });
    });
}

/// Run `read` under the time limit; return its outcome and the peak of bytes held while it
/// ran beyond what was held before. A panic or a hang fails the test, naming `what`.
fn measured(what: &str, read: impl FnOnce() -> Outcome) -> (Outcome, usize) {
    watchdog();
    *RUNNING.lock().unwrap_or_else(|e| e.into_inner()) = Some((what.to_string(), Instant::now()));
    let base = CURRENT.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let outcome = catch_unwind(AssertUnwindSafe(read));
    let peak = PEAK.load(Ordering::Relaxed).saturating_sub(base);
    *RUNNING.lock().unwrap_or_else(|e| e.into_inner()) = None;
    match outcome {
        Ok(outcome) => (outcome, peak),
        Err(_) => panic!("{what}: the reader panicked"),
    }
}

fn check_bound(what: &str, input_bytes: usize, peak: usize, limit: Bound) {
    let bound = limit.per_byte * input_bytes + limit.constant;
    assert!(
        peak <= bound,
        "{what}: {peak} bytes allocated at the peak for {input_bytes} bytes of input (bound {bound})"
    );
}

fn input_error(e: InputError) -> String {
    e.to_string()
}

// ---------------------------------------------------------------------------------------------
// Mutations

/// SplitMix64: small, fast and the same everywhere.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Words that readers treat specially.
const TEXT_WORDS: &[&str] = &[
    "0",
    "-1",
    "1",
    "-0",
    "+1",
    "4294967295",
    "4294967296",
    "3000000000",
    "18446744073709551615",
    "18446744073709551611",
    "-5",
    "99999999999999999999",
    "1e308",
    "1e309",
    "-1e-320",
    "nan",
    "inf",
    "NaN",
    "0x10",
    "\u{feff}",
    "\u{e9}",
    "\n",
    "\r\n",
    " ",
    "\t",
    "#",
    ",",
    "\"",
    "=",
    "[",
    "]",
    "[[camera]]",
    "[files]",
    "PINHOLE",
    "OPENCV",
    "FISHEYE",
];

/// Values for binary fields (little-endian u64, i32 and f64 bits).
const BINARY_WORDS: &[u64] = &[
    0,
    1,
    2,
    u32::MAX as u64,
    u64::MAX,
    u64::MAX - 4,
    1 << 63,
    1 << 40,
    3_000_000_000,
];

/// A random byte: for text mostly printable ASCII, so that the text stays UTF-8.
fn byte(rng: &mut Rng, binary: bool) -> u8 {
    if binary || rng.below(8) == 0 {
        rng.next() as u8
    } else {
        b" \n\t0123456789.-+eE,abcxyzXYZ#\"=[]_"[rng.below(34)]
    }
}

fn mutate(rng: &mut Rng, seed: &[u8], binary: bool) -> Vec<u8> {
    let mut data = seed.to_vec();
    // Mostly one change, so that the reader gets past it and on to the rest.
    let changes = if rng.below(4) == 0 {
        2 + rng.below(3)
    } else {
        1
    };
    for _ in 0..changes {
        let n = data.len();
        let at = rng.below(n + 1);
        match rng.below(if binary { 8 } else { 7 }) {
            0 if n > 0 => data[at.min(n - 1)] = byte(rng, binary),
            1 => {
                let word = TEXT_WORDS[rng.below(TEXT_WORDS.len())];
                data.splice(at..at, word.bytes());
            }
            2 if n > 0 => {
                let end = (at + 1 + rng.below(64)).min(n);
                data.drain(at.min(end)..end);
            }
            3 if n > 0 => {
                // Copy a piece elsewhere: repeated lines, records, tables.
                let start = rng.below(n);
                let end = (start + 1 + rng.below(256)).min(n);
                let piece = data[start..end].to_vec();
                let to = rng.below(data.len() + 1);
                data.splice(to..to, piece);
            }
            4 => data.truncate(at),
            5 if !binary => {
                // Replace the word at `at` with a special one.
                let is_space = |b: &u8| b.is_ascii_whitespace() || *b == b',';
                let start = data[..at].iter().rposition(is_space).map_or(0, |i| i + 1);
                let end = data[at..].iter().position(is_space).map_or(n, |i| at + i);
                let word = TEXT_WORDS[rng.below(TEXT_WORDS.len())];
                data.splice(start..end, word.bytes());
            }
            6 if binary && n >= 8 => {
                let at = rng.below(n - 7);
                let v = BINARY_WORDS[rng.below(BINARY_WORDS.len())];
                data[at..at + 8].copy_from_slice(&v.to_le_bytes());
            }
            7 if binary && n >= 4 => {
                let at = rng.below(n - 3);
                let v = [0i32, -1, 5, 6, 11, 12, i32::MIN][rng.below(7)];
                data[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
            _ => {
                let b = byte(rng, binary);
                data.insert(at, b);
            }
        }
    }
    data
}

// ---------------------------------------------------------------------------------------------
// Seeds and files

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("krarup-fuzz-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn bal_seeds() -> Vec<Vec<u8>> {
    let dir = repo().join("tests/data");
    let mut seeds: Vec<Vec<u8>> = [
        "dubrovnik-1-1-pre.txt",
        "dubrovnik-3-7-pre.txt",
        "dubrovnik-3-7-18-pre.txt",
    ]
    .iter()
    .map(|n| std::fs::read(dir.join(n)).unwrap())
    .collect();
    seeds.push(b"1 1 1\n0 0 -1.5e+01 2.5\n0\n0\n0\n0\n0\n-5\n500\n0\n0\n1\n2\n3\n".to_vec());
    seeds
}

fn bzip2(data: &[u8]) -> Vec<u8> {
    let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::fast());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

fn colmap_seed() -> ColmapModel {
    let cameras = vec![
        ColmapCamera {
            id: 1,
            model: CameraModel::SimpleRadial,
            width: 800,
            height: 600,
            params: vec![812.5, 400.0, 300.0, -0.071],
        },
        ColmapCamera {
            id: 7,
            model: CameraModel::OpenCv,
            width: 640,
            height: 480,
            params: vec![500.1, 499.9, 320.2, 239.8, 0.01, -0.002, 1e-4, -3e-5],
        },
        ColmapCamera {
            id: 3,
            model: CameraModel::SimplePinhole,
            width: 10,
            height: 10,
            params: vec![1.0 / 3.0, 5.0, 5.0],
        },
    ];
    let p2 = |x: f64, y: f64, id: Option<u64>| ColmapPoint2D {
        xy: [x, y],
        point3d: id,
    };
    let images = vec![
        ColmapImage {
            id: 4,
            qvec: [0.9, 0.1, -0.2, 0.3],
            tvec: [0.1, 1e-300, -2.5],
            camera_id: 1,
            name: "a/img 1.jpg".into(),
            points2d: vec![
                p2(10.5, 20.25, Some(100)),
                p2(0.1, 0.2, None),
                p2(-3.0, 2.5, Some(5)),
            ],
        },
        ColmapImage {
            id: 9,
            qvec: [-1.0, 0.0, 0.0, 0.0],
            tvec: [0.0, -0.0, 1.0],
            camera_id: 7,
            name: "b.png".into(),
            points2d: vec![p2(1.0, 2.0, Some(5)), p2(3.0, 4.0, Some(100))],
        },
        ColmapImage {
            id: 2,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0, 0.0, 0.0],
            camera_id: 3,
            name: "empty.jpg".into(),
            points2d: vec![],
        },
    ];
    let points = vec![
        ColmapPoint3D {
            id: 100,
            xyz: [1.0, 2.0, 3.0e10],
            rgb: [255, 0, 17],
            error: 0.75,
            track: vec![(4, 0), (9, 1)],
        },
        ColmapPoint3D {
            id: 5,
            xyz: [-0.1, std::f64::consts::PI, 1e-7],
            rgb: [1, 2, 3],
            error: -1.0,
            track: vec![(9, 0), (4, 2)],
        },
        ColmapPoint3D {
            id: 6,
            xyz: [0.0, 0.0, 1.0],
            rgb: [0, 0, 0],
            error: 0.0,
            track: vec![],
        },
    ];
    ColmapModel {
        folder: PathBuf::new(),
        format: ColmapFormat::Text,
        cameras,
        images,
        points,
    }
}

/// The files of a folder, by name.
fn files_of(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    files.sort();
    files
}

/// A small project with every optional table and camera key.
fn full_project() -> Vec<(String, Vec<u8>)> {
    let toml = r#"name = "every table"
angle_unit = "deg"
image_unit = "mm"
sigma_image = 0.005
flying_height = 100.0
sigma_control_xy = 0.02
sigma_control_z = 0.03
sigma_gnss = 0.05

[files]
images = "images.csv"
observations = "observations.csv"
control = "control.csv"
points = "points.csv"
gnss = "gnss.csv"

[[camera]]
id = "c"
principal_distance = 50.0
principal_point = [0.1, -0.1]
K1 = 1e-5
estimate = ["K1", "principal_point"]
sigmas = { K1 = 1e-4 }

[adjustment]
method = "danish"
soft_max_iterations = 20
"#;
    let images = "image,camera,X0,Y0,Z0,omega,phi,kappa,fixed\n\
        1,c,0,0,100,0,0,0,0\n2,c,30,0,100,0.1,0,0,0\n3,c,,,,,,,\n";
    let mut obs = String::from("image,point,x,y,sigma\n");
    let pts = [
        (1, 0.0, 0.0),
        (2, 10.0, 0.0),
        (3, 0.0, 10.0),
        (4, 10.0, 10.0),
    ];
    for im in 1..=3 {
        for (k, (p, x, y)) in pts.iter().enumerate() {
            let s = if k == 0 { "0.004" } else { "" };
            obs.push_str(&format!(
                "{im},{p},{:.4},{:.4},{s}\n",
                (x - 15.0 * (im - 1) as f64) * 0.5,
                y * 0.5
            ));
        }
    }
    let control =
        "point,X,Y,Z,sigma_xy,sigma_z,check\n1,0,0,0,0.01,0.01,0\n2,10,0,0,,0.02,0\n4,10,10,0,,,1\n";
    let points = "point,X,Y,Z\n3,0,10,0\n";
    let gnss = "image,X,Y,Z,sigma\n1,0,0,100,0.05\n2,30,0,100,\n";
    [
        ("project.toml", toml),
        ("images.csv", images),
        ("observations.csv", obs.as_str()),
        ("control.csv", control),
        ("points.csv", points),
        ("gnss.csv", gnss),
    ]
    .iter()
    .map(|(n, t)| (n.to_string(), t.as_bytes().to_vec()))
    .collect()
}

/// Fuzz a reader of a folder of files: each iteration mutates one file of a seed folder,
/// writes the folder and reads it with `read`.
fn fuzz_folder(
    name: &str,
    seeds: &[Vec<(String, Vec<u8>)>],
    binary: bool,
    limit: Bound,
    read: fn(&Path) -> Outcome,
) -> (usize, usize) {
    let _turn = one_at_a_time();
    let mut rng = Rng(seed() ^ name.len() as u64);
    let (mut ok, mut refused) = (0, 0);
    let mut worst = 0.0f64;
    for (k, files) in seeds.iter().enumerate() {
        let dir = scratch(&format!("{name}-seed"));
        for (file, bytes) in files {
            std::fs::write(dir.join(file), bytes).unwrap();
        }
        assert_eq!(read(&dir), Ok(()), "{name}: seed {k} must read");
    }
    let base = scratch(name);
    for i in 0..iterations() {
        // A new folder each time (rewriting a file in place can make the file system flush it).
        let dir = base.join(i.to_string());
        std::fs::create_dir(&dir).unwrap();
        let files = &seeds[rng.below(seeds.len())];
        let victim = rng.below(files.len());
        let mut size = 0;
        for (k, (file, bytes)) in files.iter().enumerate() {
            let bytes = if k == victim {
                mutate(&mut rng, bytes, binary)
            } else {
                bytes.clone()
            };
            size += bytes.len();
            std::fs::write(dir.join(file), &bytes).unwrap();
        }
        let what = format!(
            "{name} iteration {i} ({})",
            dir.join(&files[victim].0).display()
        );
        let path = dir.clone();
        let (outcome, peak) = measured(&what, move || read(&path));
        check_bound(&what, size, peak, limit);
        let _ = std::fs::remove_dir_all(&dir);
        worst = worst.max(peak as f64 / size as f64);
        match outcome {
            Ok(()) => ok += 1,
            Err(m) => {
                if verbose() {
                    eprintln!("{m}");
                }
                refused += 1
            }
        }
    }
    eprintln!("{name}: {ok} read, {refused} refused; peak bytes per input byte at most {worst:.1}");
    (ok, refused)
}

// ---------------------------------------------------------------------------------------------
// The fuzz runs

/// The numbers of a BAL file that was read, bit for bit those of the simplest reading of its
/// text (split at white space, `str::parse`): the reader's fast paths change nothing.
fn same_as_reference(path: &Path, bal: &krarup_core::BalProblem) {
    let text = std::fs::read_to_string(path).unwrap();
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let words: Vec<&str> = text.split_ascii_whitespace().collect();
    let mut expected = Vec::new();
    let mut got: Vec<f64> = Vec::new();
    for (k, (c, p, xy)) in bal.observations.iter().enumerate() {
        let w = &words[3 + 4 * k..7 + 4 * k];
        assert_eq!(
            (w[0].parse(), w[1].parse()),
            (Ok(*c), Ok(*p)),
            "{}",
            path.display()
        );
        expected.extend([w[2], w[3]]);
        got.extend(xy);
    }
    expected.extend(&words[3 + 4 * bal.observations.len()..]);
    got.extend(bal.cameras.iter().flatten());
    got.extend(bal.points.iter().flatten());
    assert_eq!(expected.len(), got.len(), "{}", path.display());
    for (w, v) in expected.iter().zip(&got) {
        let x: f64 = w.parse().unwrap();
        assert_eq!(x.to_bits(), v.to_bits(), "{}: '{w}'", path.display());
    }
}

#[test]
fn fuzz_bal_text() {
    let _turn = one_at_a_time();
    let seeds = bal_seeds();
    let mut rng = Rng(seed());
    let dir = scratch("bal-text");
    for (k, seed) in seeds.iter().enumerate() {
        std::fs::write(dir.join("seed.txt"), seed).unwrap();
        std::fs::write(dir.join("seed.txt.bz2"), bzip2(seed)).unwrap();
        for name in ["seed.txt", "seed.txt.bz2"] {
            assert!(read_bal(&dir.join(name)).is_ok(), "seed {k} must read");
        }
    }
    let (mut ok, mut refused) = (0, 0);
    for i in 0..iterations() {
        let k = rng.below(seeds.len());
        let data = mutate(&mut rng, &seeds[k], false);
        let path = dir.join(format!("p{i}.txt"));
        std::fs::write(&path, &data).unwrap();
        let what = format!("BAL text iteration {i} ({})", path.display());
        let p = path.clone();
        let (outcome, peak) = measured(&what, move || {
            read_bal(&p)
                .map(|b| same_as_reference(&p, &b))
                .map_err(input_error)
        });
        check_bound(&what, data.len(), peak, READER_BOUND);
        let _ = std::fs::remove_file(&path);
        if let Err(message) = &outcome {
            if verbose() {
                eprintln!("{message}");
            }
            assert!(
                message.starts_with(&path.display().to_string()),
                "{message}"
            );
            refused += 1;
        } else {
            ok += 1;
        }
    }
    eprintln!("BAL text: {ok} read, {refused} refused");
    assert!(refused > 0 && ok > 0, "the mutations should give both");
}

#[test]
fn fuzz_bal_bz2() {
    let _turn = one_at_a_time();
    let seeds = bal_seeds();
    let mut rng = Rng(seed() ^ 0xb2);
    let dir = scratch("bal-bz2");
    let (mut ok, mut refused) = (0, 0);
    for i in 0..iterations() {
        let k = rng.below(seeds.len());
        let text = mutate(&mut rng, &seeds[k], false);
        // Half the inputs: the text mutated, then compressed; the others: the compressed
        // stream itself mutated (or two streams, one after the other).
        let bytes = match rng.below(4) {
            0 | 1 => bzip2(&text),
            2 => mutate(&mut rng, &bzip2(&text), true),
            _ => {
                let cut = rng.below(text.len() + 1);
                [bzip2(&text[..cut]), bzip2(&text[cut..])].concat()
            }
        };
        let path = dir.join(format!("p{i}.txt.bz2"));
        std::fs::write(&path, &bytes).unwrap();
        let what = format!("BAL bz2 iteration {i} ({})", path.display());
        let p = path.clone();
        let (outcome, peak) =
            measured(&what, move || read_bal(&p).map(|_| ()).map_err(input_error));
        check_bound(&what, text.len().max(bytes.len()), peak, BZ2_BOUND);
        let _ = std::fs::remove_file(&path);
        if let Err(message) = &outcome {
            if verbose() {
                eprintln!("{message}");
            }
            assert!(
                message.starts_with(&path.display().to_string()),
                "{message}"
            );
            refused += 1;
        } else {
            ok += 1;
        }
    }
    eprintln!("BAL bz2: {ok} read, {refused} refused");
    assert!(refused > 0 && ok > 0, "the mutations should give both");
}

fn colmap_seeds(format: ColmapFormat) -> Vec<Vec<(String, Vec<u8>)>> {
    let dir = scratch(&format!("colmap-seed-{}", format.name()));
    write_colmap(&dir, &colmap_seed(), format).unwrap();
    vec![files_of(&dir)]
}

fn read_colmap_folder(p: &Path) -> Outcome {
    read_colmap(p).map(|_| ()).map_err(input_error)
}

#[test]
fn fuzz_colmap_text() {
    let (ok, refused) = fuzz_folder(
        "colmap-text",
        &colmap_seeds(ColmapFormat::Text),
        false,
        READER_BOUND,
        read_colmap_folder,
    );
    assert!(refused > 0 && ok > 0, "the mutations should give both");
}

#[test]
fn fuzz_colmap_binary() {
    let (ok, refused) = fuzz_folder(
        "colmap-binary",
        &colmap_seeds(ColmapFormat::Binary),
        true,
        READER_BOUND,
        read_colmap_folder,
    );
    assert!(refused > 0 && ok > 0, "the mutations should give both");
}

#[test]
fn fuzz_project() {
    let demo = repo().join("python/krarup/examples/demo");
    let demo: Vec<(String, Vec<u8>)> = files_of(&demo)
        .into_iter()
        .filter(|(n, _)| {
            [
                "project.toml",
                "images.csv",
                "observations.csv",
                "control.csv",
            ]
            .contains(&n.as_str())
        })
        .collect();
    let (ok, refused) = fuzz_folder(
        "project",
        &[demo, full_project()],
        false,
        PROJECT_BOUND,
        |p| {
            // The block checks as well (datum, approximations): they see mutated blocks too.
            read_project(p).map(|_| ()).map_err(|e| e.to_string())
        },
    );
    assert!(refused > 0 && ok > 0, "the mutations should give both");
}

// ---------------------------------------------------------------------------------------------
// Hostile inputs (issue 17, item 1)

fn bal_error(path: &Path) -> (InputError, usize) {
    let p = path.to_path_buf();
    let (outcome, peak) = measured(&path.display().to_string(), move || {
        read_bal(&p).map(|_| ()).map_err(input_error)
    });
    assert!(outcome.is_err(), "{} must be refused", path.display());
    (read_bal(path).unwrap_err(), peak)
}

#[test]
fn huge_header_counts_allocate_nothing_for_them() {
    let _turn = one_at_a_time();
    let dir = scratch("huge-header");
    for (name, text) in [
        ("obs.txt", "5 30 3000000000\n0 0 1 2\n"),
        ("cams.txt", "4000000000 1 0\n1 2 3\n"),
        ("points.txt", "0 4294967294 0\n"),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let (e, peak) = bal_error(&path);
        assert_eq!(e.file, path);
        assert!(e.message.contains("ends early"), "{e}");
        check_bound(name, text.len(), peak, READER_BOUND);
        assert!(peak < 1 << 20, "{name}: {peak} bytes");
    }
    let e = read_bal(&dir.join("obs.txt")).unwrap_err();
    assert_eq!(
        (e.line, e.field.as_deref()),
        (Some(3), Some("camera_index"))
    );
    // A count beyond u32: refused as out of range, naming the field.
    let path = dir.join("over.txt");
    std::fs::write(&path, "1 1 99999999999\n").unwrap();
    let e = read_bal(&path).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("num_observations"));
}

#[test]
fn a_bzip2_bomb_is_refused_early() {
    let _turn = one_at_a_time();
    let dir = scratch("bomb");
    // 48 MB of blanks after a header, as 48 streams of 1 MB (compressed once).
    let mega = bzip2(&vec![b' '; 1 << 20]);
    for (name, head) in [
        ("blanks", &b""[..]),
        ("after-header", &b"1 1 1\n0 0 1 2\n"[..]),
    ] {
        let mut bytes = bzip2(head);
        for _ in 0..48 {
            bytes.extend_from_slice(&mega);
        }
        let path = dir.join(format!("{name}.txt.bz2"));
        std::fs::write(&path, &bytes).unwrap();
        let (e, peak) = bal_error(&path);
        assert_eq!(e.file, path);
        assert!(
            e.message.contains("decompressed text") && e.message.contains("not a BAL file"),
            "{e}"
        );
        // Refused after a little of the 48 MB: memory stays at the buffers' size.
        assert!(peak < BZ2_BOUND.constant, "{name}: {peak} bytes");
    }
    // The same text, 2 MB of blanks, uncompressed.
    let path = dir.join("blanks.txt");
    std::fs::write(&path, vec![b' '; 2 << 20]).unwrap();
    let (e, _) = bal_error(&path);
    assert!(e.message.contains("not a BAL file"), "{e}");
    // One word of 1 MB.
    let path = dir.join("word.txt");
    std::fs::write(&path, vec![b'1'; 1 << 20]).unwrap();
    let (e, peak) = bal_error(&path);
    assert!(e.message.contains("more than"), "{e}");
    assert_eq!(e.field.as_deref(), Some("num_cameras"));
    check_bound("word", 1 << 20, peak, READER_BOUND);
}

#[test]
fn multi_stream_bzip2_is_read_whole() {
    let _turn = one_at_a_time();
    let dir = scratch("multi");
    let text = std::fs::read(repo().join("tests/data/dubrovnik-3-7-pre.txt")).unwrap();
    let plain = dir.join("p.txt");
    std::fs::write(&plain, &text).unwrap();
    let expected = read_bal(&plain).unwrap();
    // Cut at a line end and inside a number: the streams join into one text.
    let line_end = text.iter().position(|&b| b == b'\n').unwrap() + 1;
    let in_number = text.len() / 2;
    for cut in [line_end, in_number, text.len()] {
        let mut bytes = bzip2(&text[..cut]);
        bytes.extend(bzip2(&text[cut..]));
        bytes.extend(bzip2(b""));
        let path = dir.join(format!("p{cut}.txt.bz2"));
        std::fs::write(&path, &bytes).unwrap();
        let got = read_bal(&path).unwrap();
        assert_eq!(got.observations, expected.observations);
        assert_eq!(got.cameras, expected.cameras);
        assert_eq!(got.points, expected.points);
    }
    // Trailing garbage after the streams is an error, not ignored.
    let mut bytes = bzip2(&text);
    bytes.extend_from_slice(b"garbage");
    let path = dir.join("garbage.txt.bz2");
    std::fs::write(&path, &bytes).unwrap();
    let e = read_bal(&path).unwrap_err();
    assert!(e.message.contains("cannot decompress"), "{e}");
}

#[test]
fn a_byte_order_mark_is_accepted() {
    let _turn = one_at_a_time();
    let dir = scratch("bom");
    let text = std::fs::read(repo().join("tests/data/dubrovnik-3-7-pre.txt")).unwrap();
    let expected = read_bal(&repo().join("tests/data/dubrovnik-3-7-pre.txt")).unwrap();
    let with_bom = ["\u{feff}".as_bytes(), &text].concat();
    std::fs::write(dir.join("p.txt"), &with_bom).unwrap();
    std::fs::write(dir.join("p.txt.bz2"), bzip2(&with_bom)).unwrap();
    for name in ["p.txt", "p.txt.bz2"] {
        let got = read_bal(&dir.join(name)).unwrap();
        assert_eq!(got.observations, expected.observations, "{name}");
    }
    // COLMAP text files, each with a mark.
    let model = dir.join("colmap");
    write_colmap(&model, &colmap_seed(), ColmapFormat::Text).unwrap();
    for (name, bytes) in files_of(&model) {
        std::fs::write(model.join(name), ["\u{feff}".as_bytes(), &bytes].concat()).unwrap();
    }
    let read = read_colmap(&model).unwrap();
    assert_eq!(read.cameras, colmap_seed().cameras);
    assert_eq!(read.points, colmap_seed().points);
}

/// The error of reading `[files] control = <path>` in a copy of the demo project.
fn control_error(name: &str, control: &Path) -> InputError {
    let dir = scratch(name);
    for (file, bytes) in files_of(&repo().join("python/krarup/examples/demo")) {
        std::fs::write(dir.join(file), bytes).unwrap();
    }
    let toml = std::fs::read_to_string(dir.join("project.toml")).unwrap();
    let toml = toml.replace(
        "control = \"control.csv\"",
        &format!("control = {:?}", control.display().to_string()),
    );
    std::fs::write(dir.join("project.toml"), toml).unwrap();
    let p = dir.clone();
    let (outcome, peak) = measured(name, move || {
        read_project_files(&p).map(|_| ()).map_err(input_error)
    });
    assert!(outcome.is_err(), "{name} must be refused");
    assert!(peak < 1 << 22, "{name}: {peak} bytes");
    read_project_files(&dir).unwrap_err()
}

#[test]
fn what_is_not_a_regular_file_is_refused_before_it_is_read() {
    let _turn = one_at_a_time();
    let zero = Path::new("/dev/zero");
    if zero.exists() {
        let e = control_error("dev-zero", zero);
        assert_eq!(e.file, zero);
        assert!(
            e.message.contains("a character device, not a regular file"),
            "{e}"
        );
        let (e, _) = bal_error(zero);
        assert!(e.message.contains("character device"), "{e}");
    }
    let dir = scratch("not-regular");
    let e = control_error("directory", &dir);
    assert_eq!(e.file, dir);
    assert!(e.message.contains("a directory, not a regular file"), "{e}");
    let fifo = dir.join("fifo.csv");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success());
    if made {
        // Opening a FIFO for reading would block until a writer comes: the time limit of
        // `measured` fails the test if it does.
        let e = control_error("fifo", &fifo);
        assert_eq!(e.file, fifo);
        assert!(
            e.message
                .contains("a named pipe (FIFO), not a regular file"),
            "{e}"
        );
        let (e, _) = bal_error(&fifo);
        assert!(e.message.contains("FIFO"), "{e}");
        // A COLMAP file that is a FIFO.
        let model = dir.join("model");
        write_colmap(&model, &colmap_seed(), ColmapFormat::Text).unwrap();
        std::fs::remove_file(model.join("points3D.txt")).unwrap();
        let status = std::process::Command::new("mkfifo")
            .arg(model.join("points3D.txt"))
            .status()
            .unwrap();
        assert!(status.success());
        let m = model.clone();
        let (outcome, _) = measured("colmap fifo", move || read_colmap_folder(&m));
        let message = outcome.unwrap_err();
        assert!(
            message.contains("points3D.txt") && message.contains("FIFO"),
            "{message}"
        );
    } else {
        eprintln!("no mkfifo here: the FIFO cases are skipped");
    }
}

#[test]
fn colmap_folder_without_cameras_names_the_missing_file() {
    let _turn = one_at_a_time();
    for format in [ColmapFormat::Binary, ColmapFormat::Text] {
        let dir = scratch(&format!("no-cameras-{}", format.name()));
        write_colmap(&dir, &colmap_seed(), format).unwrap();
        let cameras = format.file_names()[0].clone();
        std::fs::remove_file(dir.join(&cameras)).unwrap();
        for e in [
            read_colmap(&dir).unwrap_err(),
            match read_project(&dir) {
                Err(krarup_core::Error::Input(e)) => e,
                other => panic!("{other:?}"),
            },
        ] {
            assert_eq!(e.file, dir);
            assert!(
                e.message.contains("taken as a COLMAP model")
                    && e.message.contains(&format!("{cameras} missing")),
                "{e}"
            );
        }
    }
}

#[test]
fn negative_colmap_point_ids_are_reported_as_written() {
    let _turn = one_at_a_time();
    // Text: a 2D point and a 3D point with id -5.
    let dir = scratch("negative-text");
    write_colmap(&dir, &colmap_seed(), ColmapFormat::Text).unwrap();
    let images = std::fs::read_to_string(dir.join("images.txt")).unwrap();
    std::fs::write(dir.join("images.txt"), images.replace(" 100\n", " -5\n")).unwrap();
    let e = read_colmap(&dir).unwrap_err();
    assert!(e.file.ends_with("images.txt"), "{e}");
    assert_eq!(e.field.as_deref(), Some("POINTS2D[1].POINT3D_ID"));
    assert!(e.message.contains("-5 is negative"), "{e}");
    assert!(e.line.is_some());
    std::fs::write(dir.join("images.txt"), images).unwrap();
    let points = std::fs::read_to_string(dir.join("points3D.txt")).unwrap();
    std::fs::write(dir.join("points3D.txt"), points.replace("\n6 ", "\n-5 ")).unwrap();
    let e = read_colmap(&dir).unwrap_err();
    assert!(e.file.ends_with("points3D.txt"), "{e}");
    assert_eq!(e.field.as_deref(), Some("POINT3D_ID"));
    assert!(e.message.contains("-5 is negative"), "{e}");
    // Binary: the u64 of -5.
    let dir = scratch("negative-binary");
    let mut model = colmap_seed();
    model.images[0].points2d[0].point3d = Some((-5i64) as u64);
    write_colmap(&dir, &model, ColmapFormat::Binary).unwrap();
    let e = read_colmap(&dir).unwrap_err();
    assert!(e.file.ends_with("images.bin"), "{e}");
    assert_eq!(e.field.as_deref(), Some("POINTS2D[0].POINT3D_ID"));
    assert!(
        e.message.contains("record 1") && e.message.contains("-5 is negative"),
        "{e}"
    );
    assert!(!e.to_string().contains("18446744073709551611"), "{e}");
}
