//! CSV tables with named columns, and input errors that name file, line and field.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// Bad input: the file, the line (1-based, when known) and the field, with a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputError {
    /// The file.
    pub file: PathBuf,
    /// The line, from 1.
    pub line: Option<usize>,
    /// The column or key.
    pub field: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl InputError {
    /// An error in `file` at `line`, field `field`.
    pub fn new(
        file: &Path,
        line: Option<usize>,
        field: Option<&str>,
        message: impl Into<String>,
    ) -> Self {
        InputError {
            file: file.to_path_buf(),
            line,
            field: field.map(str::to_owned),
            message: message.into(),
        }
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ", line {line}")?;
        }
        if let Some(field) = &self.field {
            write!(f, ", field '{field}'")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for InputError {}

/// What a path that is not a regular file is, for messages.
fn kind_of(file_type: std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if file_type.is_fifo() {
            return "a named pipe (FIFO)";
        }
        if file_type.is_char_device() {
            return "a character device";
        }
        if file_type.is_block_device() {
            return "a block device";
        }
        if file_type.is_socket() {
            return "a socket";
        }
    }
    if file_type.is_dir() {
        "a directory"
    } else {
        "not a regular file"
    }
}

/// Open `path` (`what` it is, for messages: "the file", "the project file") for reading,
/// with its size, if it is a regular file (links followed). A FIFO, a device, a socket or a
/// directory is refused from its metadata before it is opened: opening a FIFO blocks, and a
/// device such as /dev/zero reads without end.
pub(crate) fn open_regular(path: &Path, what: &str) -> Result<(std::fs::File, u64), InputError> {
    let fail = |message: String| InputError::new(path, None, None, message);
    let not_regular = |t| {
        format!(
            "cannot read {what}: it is {}, not a regular file",
            kind_of(t)
        )
    };
    let meta = std::fs::metadata(path).map_err(|e| fail(format!("cannot read {what}: {e}")))?;
    if !meta.is_file() {
        return Err(fail(not_regular(meta.file_type())));
    }
    let file = std::fs::File::open(path).map_err(|e| fail(format!("cannot read {what}: {e}")))?;
    // What was opened may have been swapped for something else meanwhile.
    let meta = file
        .metadata()
        .map_err(|e| fail(format!("cannot read {what}: {e}")))?;
    if !meta.is_file() {
        return Err(fail(not_regular(meta.file_type())));
    }
    Ok((file, meta.len()))
}

/// The bytes of a regular file (see [`open_regular`]), at most as many as its size said
/// when it was opened: memory is bounded by the file's own size.
pub(crate) fn read_regular_bytes(path: &Path, what: &str) -> Result<Vec<u8>, InputError> {
    use std::io::Read;
    let (file, size) = open_regular(path, what)?;
    let mut bytes = Vec::with_capacity(usize::try_from(size).unwrap_or(0));
    file.take(size)
        .read_to_end(&mut bytes)
        .map_err(|e| InputError::new(path, None, None, format!("cannot read {what}: {e}")))?;
    Ok(bytes)
}

/// The whole of a regular file as text (see [`open_regular`]), at most as many bytes as its
/// size said when it was opened. A byte order mark at the start is dropped.
pub(crate) fn read_regular(path: &Path, what: &str) -> Result<String, InputError> {
    let bytes = read_regular_bytes(path, what)?;
    let mut text = String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let line = 1 + e.as_bytes()[..at].iter().filter(|&&b| b == b'\n').count();
        InputError::new(path, Some(line), None, "the text is not valid UTF-8")
    })?;
    if text.starts_with('\u{feff}') {
        text.drain(..3);
    }
    Ok(text)
}

/// One row of a table, with access to its fields by column name.
pub struct Row<'t> {
    table: &'t Table,
    record: &'t csv::StringRecord,
    /// The line of the row in the file.
    pub line: usize,
}

/// A CSV table read whole.
pub struct Table {
    /// The file it came from.
    pub path: PathBuf,
    columns: HashMap<String, usize>,
    records: Vec<(usize, csv::StringRecord)>,
}

impl Table {
    /// Read a CSV file with a header row; `required` columns must be present.
    pub fn read(path: &Path, required: &[&str]) -> Result<Table, InputError> {
        let text = read_regular(path, "the file")?;
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .flexible(false)
            .from_reader(text.as_bytes());
        let headers = reader
            .headers()
            .map_err(|e| csv_error(path, &text, e))?
            .clone();
        let mut columns = HashMap::new();
        for (i, h) in headers.iter().enumerate() {
            let name = h.trim_start_matches('\u{feff}').to_string();
            if name.is_empty() {
                return Err(InputError::new(
                    path,
                    Some(1),
                    None,
                    format!("column {} of the header is empty", i + 1),
                ));
            }
            if columns.insert(name.clone(), i).is_some() {
                return Err(InputError::new(
                    path,
                    Some(1),
                    Some(&name),
                    "the column appears twice in the header",
                ));
            }
        }
        for &r in required {
            if !columns.contains_key(r) {
                return Err(InputError::new(
                    path,
                    Some(1),
                    Some(r),
                    format!(
                        "required column is missing (required: {})",
                        required.join(",")
                    ),
                ));
            }
        }
        let mut records = Vec::new();
        // Lines counted from the byte offsets: the csv crate's own line numbers are one short
        // for files with CRLF line ends.
        let (mut counted_to, mut line) = (0usize, 1usize);
        for rec in reader.records() {
            let rec = rec.map_err(|e| csv_error(path, &text, e))?;
            let mut start = rec.position().map_or(counted_to, |p| p.byte() as usize);
            // The position may be that of blank lines before the record.
            while matches!(text.as_bytes().get(start), Some(b'\n' | b'\r')) {
                start += 1;
            }
            line += text.as_bytes()[counted_to..start.max(counted_to)]
                .iter()
                .filter(|&&b| b == b'\n')
                .count();
            counted_to = start.max(counted_to);
            if rec.iter().all(|f| f.is_empty()) {
                continue;
            }
            records.push((line, rec));
        }
        Ok(Table {
            path: path.to_path_buf(),
            columns,
            records,
        })
    }

    /// Warnings for header columns that are not in `known` but differ from one of them only
    /// by case or spacing (`Check` for `check`): such a column is silently ignored otherwise.
    pub fn near_misses(&self, known: &[&str]) -> Vec<String> {
        let fold = |s: &str| -> String {
            s.chars()
                .filter(|c| !c.is_whitespace() && *c != '_' && *c != '-')
                .flat_map(char::to_lowercase)
                .collect()
        };
        let mut names: Vec<(&String, &usize)> = self.columns.iter().collect();
        names.sort_by_key(|(_, &i)| i);
        names
            .into_iter()
            .filter(|(name, _)| !known.contains(&name.as_str()))
            .filter_map(|(name, _)| {
                let meant = known.iter().find(|k| fold(k) == fold(name))?;
                Some(format!(
                    "{}: column '{name}' is not a column of this file and is ignored; did you \
                     mean '{meant}'? (column names are case-sensitive)",
                    self.path.display()
                ))
            })
            .collect()
    }

    /// Whether the table has the column.
    pub fn has(&self, column: &str) -> bool {
        self.columns.contains_key(column)
    }

    /// The rows, in file order.
    pub fn rows(&self) -> impl Iterator<Item = Row<'_>> {
        self.records.iter().map(move |(line, record)| Row {
            table: self,
            record,
            line: *line,
        })
    }
}

fn csv_error(path: &Path, text: &str, e: csv::Error) -> InputError {
    let line = e.position().map(|p| {
        let mut end = (p.byte() as usize).min(text.len());
        while matches!(text.as_bytes().get(end), Some(b'\n' | b'\r')) {
            end += 1;
        }
        1 + text.as_bytes()[..end]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
    });
    let message = match e.kind() {
        csv::ErrorKind::UnequalLengths {
            expected_len, len, ..
        } => format!("the row has {len} fields, the header {expected_len}"),
        csv::ErrorKind::Utf8 { .. } => "the text is not valid UTF-8".to_string(),
        _ => e.to_string(),
    };
    InputError::new(path, line, None, message)
}

impl Row<'_> {
    fn raw(&self, column: &str) -> Option<&str> {
        self.table
            .columns
            .get(column)
            .and_then(|&i| self.record.get(i))
    }

    fn error(&self, column: &str, message: impl Into<String>) -> InputError {
        InputError::new(&self.table.path, Some(self.line), Some(column), message)
    }

    /// A non-empty identifier.
    pub fn id(&self, column: &str) -> Result<String, InputError> {
        match self.raw(column) {
            Some(s) if !s.is_empty() => Ok(s.to_string()),
            _ => Err(self.error(column, "the identifier is empty")),
        }
    }

    /// A finite number.
    pub fn number(&self, column: &str) -> Result<f64, InputError> {
        let s = self.raw(column).unwrap_or("");
        if s.is_empty() {
            return Err(self.error(column, "the value is empty"));
        }
        let v: f64 = s
            .parse()
            .map_err(|_| self.error(column, format!("'{s}' is not a number")))?;
        if !v.is_finite() {
            return Err(self.error(column, format!("'{s}' is not a finite number")));
        }
        Ok(v)
    }

    /// An optional number: `None` for a missing column or an empty cell.
    pub fn optional_number(&self, column: &str) -> Result<Option<f64>, InputError> {
        match self.raw(column) {
            None | Some("") => Ok(None),
            Some(_) => self.number(column).map(Some),
        }
    }

    /// An optional positive number (a sigma).
    pub fn optional_sigma(&self, column: &str) -> Result<Option<f64>, InputError> {
        match self.optional_number(column)? {
            Some(v) if v <= 0.0 => Err(self.error(
                column,
                format!("a standard deviation must be positive, got {v}"),
            )),
            other => Ok(other),
        }
    }

    /// An optional 0/1 flag (empty or missing: false).
    pub fn flag(&self, column: &str) -> Result<bool, InputError> {
        match self.raw(column) {
            None | Some("") | Some("0") => Ok(false),
            Some("1") => Ok(true),
            Some(s) => Err(self.error(column, format!("expected 0 or 1, got '{s}'"))),
        }
    }

    /// An error about this row.
    pub fn fail(&self, column: &str, message: impl Into<String>) -> InputError {
        self.error(column, message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(name: &str, text: &str) -> Result<Table, InputError> {
        let path = std::env::temp_dir().join(format!("krarup-table-{}-{name}", std::process::id()));
        std::fs::write(&path, text).unwrap();
        let t = Table::read(&path, &["a", "b"]);
        std::fs::remove_file(&path).unwrap();
        t
    }

    #[test]
    fn columns_that_differ_from_a_known_one_by_case_or_spacing_are_named() {
        let t = table("near.csv", "a,b,Check,sigma xy,comment\n1,2,1,0.1,x\n").unwrap();
        let w = t.near_misses(&["a", "b", "sigma_xy", "check"]);
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(w[0].contains("column 'Check'") && w[0].contains("did you mean 'check'"));
        assert!(w[1].contains("column 'sigma xy'") && w[1].contains("'sigma_xy'"));
        assert!(t.near_misses(&["a", "b"]).is_empty());
    }

    #[test]
    fn lines_are_file_lines_with_lf_and_crlf_and_blank_lines() {
        for (name, eol) in [("lf", "\n"), ("crlf", "\r\n")] {
            let text = ["a,b", "1,2", "", "3,x", "5,6"].join(eol) + eol;
            let t = table(name, &text).unwrap();
            let lines: Vec<usize> = t.rows().map(|r| r.line).collect();
            assert_eq!(lines, [2, 4, 5], "{name}");
            let err = t.rows().nth(1).unwrap().number("b").unwrap_err();
            assert_eq!(err.line, Some(4), "{name}");
            let bad = ["a,b", "1,2", "3,4,5"].join(eol) + eol;
            let Err(e) = table(&format!("{name}-bad"), &bad) else {
                panic!("a row with three fields must be refused");
            };
            assert_eq!(e.line, Some(3), "{name}");
        }
    }
}
