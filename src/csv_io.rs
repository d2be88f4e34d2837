//! Numeric CSV tables through the `csv` crate: headers checked by name, every cell parsed as a
//! finite number with errors naming file, line and column, and outputs written to a temporary
//! file that is renamed into place when complete (an interrupted write never leaves a partial
//! file under the final name, and an output never replaces one of the inputs).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// A numeric table: its header names and rows of finite numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// Column names, as in the file (trimmed).
    pub headers: Vec<String>,
    /// Rows, each as long as `headers`.
    pub rows: Vec<Vec<f64>>,
}

impl Table {
    /// Index of column `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.headers.iter().position(|h| h == name)
    }
}

/// Largest table read (rows × columns), to keep memory bounded on hostile input.
pub const MAX_CELLS: usize = 50_000_000;

/// A CSV reader of `path` (rows of any length, cells trimmed) and its header names.
fn open_csv(path: &Path) -> Result<(csv::Reader<std::fs::File>, Vec<String>)> {
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let headers: Vec<String> = rdr
        .headers()
        .with_context(|| format!("{}: header line", path.display()))?
        .iter()
        .map(str::to_owned)
        .collect();
    Ok((rdr, headers))
}

/// Read `path`: a header line, then rows of numbers (empty lines and lines starting with `#`
/// are skipped). `required` columns must appear in this order at the start.
pub fn read_table(path: &Path, required: &[&str]) -> Result<Table> {
    let (mut rdr, headers) = open_csv(path)?;
    for (i, want) in required.iter().enumerate() {
        if headers.get(i).map(String::as_str) != Some(want) {
            bail!(
                "{}: column {} must be {want:?} (header: {})",
                path.display(),
                i + 1,
                headers.join(",")
            );
        }
    }
    let mut rows = Vec::new();
    for rec in rdr.records() {
        let rec = rec.with_context(|| format!("reading {}", path.display()))?;
        let line = rec.position().map_or(0, csv::Position::line);
        // Comments by hand: the crate's own comment handling does not count those lines.
        if rec.get(0).is_some_and(|c| c.starts_with('#')) || rec.iter().all(str::is_empty) {
            continue;
        }
        if rec.len() != headers.len() {
            bail!(
                "{} line {line}: {} cells, the header has {}",
                path.display(),
                rec.len(),
                headers.len()
            );
        }
        let row: Vec<f64> = rec
            .iter()
            .enumerate()
            .map(|(c, cell)| {
                cell.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .with_context(|| {
                        format!(
                            "{} line {line}, column {} ({}): {cell:?} is not a finite number",
                            path.display(),
                            c + 1,
                            headers[c]
                        )
                    })
            })
            .collect::<Result<_>>()?;
        rows.push(row);
        if rows.len().saturating_mul(headers.len()) > MAX_CELLS {
            bail!("{}: more than {MAX_CELLS} cells", path.display());
        }
    }
    Ok(Table { headers, rows })
}

/// A table of text cells (a recording's `ticks.csv`: numbers, empty cells and a text column).
#[derive(Debug, Clone, PartialEq)]
pub struct TextTable {
    /// Column names, as in the file (trimmed).
    pub headers: Vec<String>,
    /// (line number in the file, cells), each row as long as `headers`.
    pub rows: Vec<(u64, Vec<String>)>,
}

impl TextTable {
    /// Index of column `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.headers.iter().position(|h| h == name)
    }
}

/// Read `path` as text cells: a header line, then rows as long as it (empty lines skipped).
/// A row of another length is an error naming the file and line, except a last row cut short
/// (a crash mid-write), which is dropped with a warning on stderr.
pub fn read_text_table(path: &Path) -> Result<TextTable> {
    let (mut rdr, headers) = open_csv(path)?;
    let mut rows = Vec::new();
    let mut short: Option<(u64, usize)> = None;
    for rec in rdr.records() {
        let rec = rec.with_context(|| format!("reading {}", path.display()))?;
        let line = rec.position().map_or(0, csv::Position::line);
        if rec.iter().all(str::is_empty) {
            continue;
        }
        if let Some((l, n)) = short {
            bail!(
                "{} line {l}: {n} cells, the header has {}",
                path.display(),
                headers.len()
            );
        }
        if rec.len() != headers.len() {
            short = Some((line, rec.len()));
            continue;
        }
        rows.push((line, rec.iter().map(str::to_owned).collect()));
        if rows.len().saturating_mul(headers.len()) > MAX_CELLS {
            bail!("{}: more than {MAX_CELLS} cells", path.display());
        }
    }
    if let Some((l, n)) = short {
        eprintln!(
            "{} line {l}: the last row has {n} of {} cells (cut short); ignored",
            path.display(),
            headers.len()
        );
    }
    Ok(TextTable { headers, rows })
}

/// Read the TOML file `path` as a `T`; errors name it as `what` (e.g. "camera file") and,
/// from the parser, the key and line.
pub fn read_toml<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{what} {}", path.display()))
}

/// Refuse an output path that is one of the inputs (same file after resolving links).
pub fn refuse_overwrite(out: &Path, inputs: &[&Path]) -> Result<()> {
    let Ok(o) = out.canonicalize() else {
        return Ok(()); // does not exist yet
    };
    for i in inputs {
        if i.canonicalize().is_ok_and(|i| i == o) {
            bail!(
                "output {} is also an input; choose another name",
                out.display()
            );
        }
    }
    Ok(())
}

/// Write `path` through `write` into a temporary file beside it, renamed to `path` when
/// `write` succeeded.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> Result<()>,
) -> Result<()> {
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file name", path.display()))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    let tmp: PathBuf = path.with_file_name(tmp_name);
    let result = (|| {
        let f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut w = std::io::BufWriter::new(f);
        write(&mut w)?;
        w.flush()
            .with_context(|| format!("writing {}", path.display()))?;
        w.get_ref()
            .sync_all()
            .with_context(|| format!("writing {}", path.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Write `text` to `path` atomically ([`write_atomically`]); errors name the file.
pub fn write_text(path: &Path, text: &str) -> Result<()> {
    write_atomically(path, |w| {
        w.write_all(text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))
    })
}

/// An output written as it goes, row by row and flushed by the caller, to `PATH.partial`,
/// renamed to `PATH` by [`Partial::finish`]: a crash or an error leaves the rows written so
/// far readable under the `.partial` name, and never a half-written file under the final one.
#[derive(Debug)]
pub struct Partial {
    path: PathBuf,
    tmp: PathBuf,
    w: std::io::BufWriter<std::fs::File>,
}

impl Partial {
    /// Create `PATH.partial` (truncated if it exists).
    pub fn create(path: &Path) -> Result<Self> {
        let mut name = path
            .file_name()
            .with_context(|| format!("{} is not a file name", path.display()))?
            .to_os_string();
        name.push(".partial");
        let tmp = path.with_file_name(name);
        let f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            w: std::io::BufWriter::new(f),
        })
    }

    /// The name the rows are written under until [`Partial::finish`].
    pub fn partial_path(&self) -> &Path {
        &self.tmp
    }

    /// Flush, sync and rename to the final name.
    pub fn finish(mut self) -> Result<()> {
        self.w
            .flush()
            .and_then(|_| self.w.get_ref().sync_all())
            .with_context(|| format!("writing {}", self.tmp.display()))?;
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("renaming {} to {}", self.tmp.display(), self.path.display()))
    }
}

impl Partial {
    fn named(&self, e: std::io::Error) -> std::io::Error {
        std::io::Error::new(e.kind(), format!("writing {}: {e}", self.tmp.display()))
    }
}

/// Write errors name the file (a full disk says which output it stopped).
impl Write for Partial {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.w.write(buf).map_err(|e| self.named(e))
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush().map_err(|e| self.named(e))
    }
}

/// The cells of one CSV record, each formatted with `Display`, as an array of `String`s:
/// `cells![tick, x, name]`.
#[macro_export]
macro_rules! cells {
    ($($e:expr),* $(,)?) => { [$($e.to_string()),*] };
}

/// A `csv` writer that writes only the records it is given (no automatic serde header) and
/// refuses a record whose length differs from the first's.
fn writer<W: Write>(w: W) -> csv::Writer<W> {
    csv::WriterBuilder::new()
        .has_headers(false)
        .flexible(false)
        .from_writer(w)
}

/// Rows written through the `csv` crate to `w`, each flushed as it is pushed (a crash leaves
/// whole rows): cells holding a comma, a quote or a line break are quoted, and a write error
/// names `path`.
pub struct CsvRows<W: Write> {
    path: PathBuf,
    w: csv::Writer<W>,
}

impl<W: Write> std::fmt::Debug for CsvRows<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CsvRows").field("path", &self.path).finish()
    }
}

impl<W: Write> CsvRows<W> {
    /// Write `header` to `w` (the file `path`) and flush.
    pub fn new<T: AsRef<[u8]>>(path: &Path, w: W, header: &[T]) -> Result<Self> {
        let mut rows = Self {
            path: path.to_path_buf(),
            w: writer(w),
        };
        rows.push(header)?;
        Ok(rows)
    }

    /// Append one record of `cells` and flush it to the file.
    pub fn push<T: AsRef<[u8]>>(&mut self, cells: &[T]) -> Result<()> {
        self.w
            .write_record(cells)
            .and_then(|()| self.w.flush().map_err(csv::Error::from))
            .with_context(|| format!("writing {}", self.path.display()))
    }

    /// Append one serde record (a struct's fields in order; `None` an empty cell), buffered:
    /// [`CsvRows::flush`] writes it out (`track` flushes once per frame, so a crash leaves
    /// whole frames).
    pub fn serialize(&mut self, record: impl serde::Serialize) -> Result<()> {
        self.w
            .serialize(record)
            .with_context(|| format!("writing {}", self.path.display()))
    }

    /// Write the buffered records to the file.
    pub fn flush(&mut self) -> Result<()> {
        self.w
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }

    /// The writer, flushed.
    pub fn into_inner(self) -> Result<W> {
        let path = self.path;
        self.w
            .into_inner()
            .map_err(|e| anyhow::anyhow!("writing {}: {}", path.display(), e.error()))
    }
}

/// A CSV document built in memory through the `csv` crate (cells quoted where needed, every
/// record as long as the header), for an output written whole with [`write_text`].
#[derive(Debug)]
pub struct CsvText(csv::Writer<Vec<u8>>);

impl CsvText {
    /// A document whose first record is `header`.
    pub fn new<T: AsRef<[u8]>>(header: &[T]) -> Result<Self> {
        let mut t = Self(writer(Vec::new()));
        t.push(header)?;
        Ok(t)
    }

    /// Append one record of `cells` (an error if its length is not the header's).
    pub fn push<T: AsRef<[u8]>>(&mut self, cells: &[T]) -> Result<()> {
        self.0.write_record(cells).context("CSV record")
    }

    /// Append one serde record (a struct's fields in order; `None` an empty cell).
    pub fn serialize(&mut self, record: impl serde::Serialize) -> Result<()> {
        self.0.serialize(record).context("CSV record")
    }

    /// The document's text.
    pub fn into_string(self) -> Result<String> {
        let bytes = self
            .0
            .into_inner()
            .map_err(|e| anyhow::anyhow!("CSV: {}", e.error()))?;
        String::from_utf8(bytes).context("CSV cells are UTF-8")
    }

    /// Write the document to `path` ([`write_text`]).
    pub fn write(self, path: &Path) -> Result<()> {
        write_text(path, &self.into_string()?)
    }
}

/// Write a numeric table (header, then rows; numbers in Rust's shortest round-trip form).
pub fn write_table(path: &Path, headers: &[String], rows: &[Vec<f64>]) -> Result<()> {
    let mut t = CsvText::new(headers)?;
    for r in rows {
        t.push(&r.iter().map(f64::to_string).collect::<Vec<_>>())?;
    }
    t.write(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_cells_name_file_line_and_column() {
        let dir = tempfile::tempdir().expect("dir");
        let p = dir.path().join("t.csv");
        std::fs::write(&p, "a,b\n1,2\n# note\n3,abc\n").expect("write");
        let e = read_table(&p, &["a", "b"]).expect_err("abc");
        let msg = format!("{e:#}");
        assert!(
            msg.contains("line 4") && msg.contains("column 2 (b)"),
            "{msg}"
        );
        std::fs::write(&p, "a,b\n1,inf\n").expect("write");
        assert!(read_table(&p, &["a"]).is_err());
        std::fs::write(&p, "a,c\n1,2\n").expect("write");
        let e = read_table(&p, &["a", "b"]).expect_err("header");
        assert!(format!("{e:#}").contains("column 2 must be \"b\""));
        std::fs::write(&p, "a,b\n1,2\n3\n").expect("write");
        assert!(read_table(&p, &["a", "b"]).is_err());
    }

    #[test]
    fn tables_round_trip_and_outputs_never_replace_inputs() {
        let dir = tempfile::tempdir().expect("dir");
        let p = dir.path().join("t.csv");
        let rows = vec![vec![0.1, -3e-300], vec![1.0 / 3.0, 12345.678]];
        write_table(&p, &["x".into(), "y".into()], &rows).expect("write");
        let t = read_table(&p, &["x", "y"]).expect("read");
        assert_eq!(t.rows, rows);
        assert!(refuse_overwrite(&p, &[&p]).is_err());
        assert!(refuse_overwrite(&dir.path().join("new.csv"), &[&p]).is_ok());
        // A failed write leaves the old file and no temporary.
        let r = write_atomically(&p, |_| bail!("disk full"));
        assert!(r.is_err());
        assert_eq!(read_table(&p, &["x", "y"]).expect("old").rows, rows);
        assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 1);
    }
}
