//! BAL files ("Bundle Adjustment in the Large"): plain text or bzip2. The header gives the
//! counts; then one line per observation (camera, point, x, y); then the nine parameters of
//! each camera and the three coordinates of each point, whitespace separated.

use std::path::{Path, PathBuf};

use super::table::InputError;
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

struct Tokens<'a> {
    path: &'a Path,
    text: &'a str,
    pos: usize,
    line: usize,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, what: &str) -> Result<(&'a str, usize), InputError> {
        let bytes = self.text.as_bytes();
        while self.pos < bytes.len() && bytes[self.pos].is_ascii_whitespace() {
            if bytes[self.pos] == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
        if self.pos >= bytes.len() {
            return Err(InputError::new(
                self.path,
                Some(self.line),
                Some(what),
                "the file ends early",
            ));
        }
        let start = self.pos;
        while self.pos < bytes.len() && !bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        Ok((&self.text[start..self.pos], self.line))
    }

    fn number(&mut self, what: &str) -> Result<f64, InputError> {
        let (tok, line) = self.next(what)?;
        match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(InputError::new(
                self.path,
                Some(line),
                Some(what),
                format!("'{tok}' is not a finite number"),
            )),
        }
    }

    fn index(&mut self, what: &str, limit: usize) -> Result<u32, InputError> {
        let (tok, line) = self.next(what)?;
        match tok.parse::<u64>() {
            Ok(v) if (v as usize) < limit => Ok(v as u32),
            Ok(v) => Err(InputError::new(
                self.path,
                Some(line),
                Some(what),
                format!("index {v} is out of range (there are {limit})"),
            )),
            Err(_) => Err(InputError::new(
                self.path,
                Some(line),
                Some(what),
                format!("'{tok}' is not an index"),
            )),
        }
    }
}

/// Read a BAL file (`.bz2` is decompressed).
pub fn read_bal(path: &Path) -> Result<BalProblem, InputError> {
    let raw = std::fs::read(path)
        .map_err(|e| InputError::new(path, None, None, format!("cannot read the file: {e}")))?;
    let text = if path.extension().is_some_and(|e| e == "bz2") {
        let bytes = super::bz2::decompress(&raw, usize::MAX).map_err(|e| {
            InputError::new(
                path,
                None,
                None,
                format!("cannot decompress the bzip2 file: {e}"),
            )
        })?;
        String::from_utf8(bytes)
            .map_err(|_| InputError::new(path, None, None, "the file is not text"))?
    } else {
        String::from_utf8(raw)
            .map_err(|_| InputError::new(path, None, None, "the file is not text"))?
    };
    let mut t = Tokens {
        path,
        text: &text,
        pos: 0,
        line: 1,
    };
    let counts = [
        t.index("num_cameras", u32::MAX as usize)?,
        t.index("num_points", u32::MAX as usize)?,
        t.index("num_observations", u32::MAX as usize)?,
    ];
    let (nc, np, no) = (counts[0] as usize, counts[1] as usize, counts[2] as usize);
    let mut observations = Vec::with_capacity(no);
    let mut seen = std::collections::HashSet::with_capacity(no);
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
    let mut cameras = Vec::with_capacity(nc);
    for _ in 0..nc {
        let mut c = [0.0; 9];
        for (k, v) in c.iter_mut().enumerate() {
            *v = t.number(["w1", "w2", "w3", "t1", "t2", "t3", "f", "k1", "k2"][k])?;
        }
        cameras.push(c);
    }
    let mut points = Vec::with_capacity(np);
    for _ in 0..np {
        points.push([t.number("X")?, t.number("Y")?, t.number("Z")?]);
    }
    if let Ok((tok, line)) = t.next("end") {
        return Err(InputError::new(
            path,
            Some(line),
            None,
            format!("unexpected '{tok}' after the last point"),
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

/// The options a BAL problem starts from. The Danish schedule keeps SPEC.md's 3 least-squares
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
