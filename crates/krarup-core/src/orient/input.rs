//! Readers of the absolute orientation's files: MODEL.csv and a stand-alone control.csv.

use std::collections::HashSet;
use std::path::Path;

use crate::io::{InputError, Table};

/// One row of control.csv (docs/format.md).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlRow {
    /// Point identifier.
    pub point: String,
    /// X, Y, Z (NaN where empty and not observed).
    pub xyz: [f64; 3],
    /// Sigma of X and Y, when the planimetry is observed.
    pub sigma_xy: Option<f64>,
    /// Sigma of Z, when the height is observed.
    pub sigma_z: Option<f64>,
    /// A check point: compared, not used.
    pub check: bool,
    /// The line in the file.
    pub line: usize,
}

/// Read MODEL.csv: `point,X,Y,Z`, identifiers unique.
pub fn read_model_points(path: &Path) -> Result<Vec<(String, [f64; 3])>, InputError> {
    let table = Table::read(path, &["point", "X", "Y", "Z"])?;
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for row in table.rows() {
        let name = row.id("point")?;
        let xyz = [row.number("X")?, row.number("Y")?, row.number("Z")?];
        if !seen.insert(name.clone()) {
            return Err(row.fail("point", format!("duplicate point '{name}'")));
        }
        out.push((name, xyz));
    }
    Ok(out)
}

/// Read control.csv as docs/format.md describes it; a missing sigma column takes
/// `sigma_xy` / `sigma_z`, and without them the file is refused.
pub fn read_control(
    path: &Path,
    sigma_xy: Option<f64>,
    sigma_z: Option<f64>,
) -> Result<Vec<ControlRow>, InputError> {
    let table = Table::read(path, &["point", "X", "Y", "Z"])?;
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for row in table.rows() {
        let point = row.id("point")?;
        let check = row.flag("check")?;
        let sigma = |col: &str, default: Option<f64>, option: &str| {
            if table.has(col) {
                row.optional_sigma(col)
            } else if check {
                Ok(None)
            } else {
                default.map(Some).ok_or_else(|| {
                    row.fail(
                        col,
                        format!("control.csv has no column {col}: add it or give {option}"),
                    )
                })
            }
        };
        let sxy = sigma("sigma_xy", sigma_xy, "--sigma-xy")?;
        let sz = sigma("sigma_z", sigma_z, "--sigma-z")?;
        let mut xyz = [f64::NAN; 3];
        for (k, col) in ["X", "Y", "Z"].iter().enumerate() {
            let used = check || if k < 2 { sxy.is_some() } else { sz.is_some() };
            match row.optional_number(col)? {
                Some(v) => xyz[k] = v,
                None if used => return Err(row.fail(col, "the value is empty")),
                None => {}
            }
        }
        if !check && sxy.is_none() && sz.is_none() {
            return Err(row.fail(
                "sigma_xy",
                format!(
                    "control point '{point}' has neither sigma_xy nor sigma_z: nothing is observed"
                ),
            ));
        }
        if !seen.insert(point.clone()) {
            return Err(row.fail("point", format!("duplicate control point '{point}'")));
        }
        out.push(ControlRow {
            point,
            xyz,
            sigma_xy: if check { None } else { sxy },
            sigma_z: if check { None } else { sz },
            check,
            line: row.line,
        });
    }
    Ok(out)
}
