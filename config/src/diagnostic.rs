//! Diagnostics: each problem found in a configuration, located as `FILE:LINE:COL` with the key
//! path of the offending value, and the error type that carries all of them.
//!
//! Loading collects every problem it can find (syntax errors, then all schema and validation
//! errors) instead of stopping at the first, so one `config check` run shows the whole list.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// One problem, located in a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Diagnostic {
    /// The file the problem is in (the configuration, or a landmarks file it names).
    pub file: PathBuf,
    /// 1-based line.
    pub line: usize,
    /// 1-based column, in characters.
    pub column: usize,
    /// Key path of the offending value, e.g. `markers[2].edge_mm` (array indices 0-based);
    /// empty for the document as a whole or for lines of a landmarks file.
    pub key_path: String,
    /// What is wrong and, where possible, what was expected.
    pub message: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}: ", self.file.display(), self.line, self.column)?;
        if !self.key_path.is_empty() {
            write!(f, "{}: ", self.key_path)?;
        }
        f.write_str(&self.message)
    }
}

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The configuration file itself could not be read.
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        /// The configuration file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file was read but is invalid; one diagnostic per problem, in file order.
    #[error("{}", DiagnosticList(diagnostics))]
    Invalid {
        /// Every problem found, sorted by file, line and column.
        diagnostics: Vec<Diagnostic>,
    },
}

impl ConfigError {
    /// The located problems; empty for [`ConfigError::Io`].
    pub fn diagnostics(&self) -> &[Diagnostic] {
        match self {
            ConfigError::Io { .. } => &[],
            ConfigError::Invalid { diagnostics } => diagnostics,
        }
    }
}

struct DiagnosticList<'a>(&'a [Diagnostic]);

impl fmt::Display for DiagnosticList<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, diagnostic) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("\n")?;
            }
            write!(f, "{diagnostic}")?;
        }
        Ok(())
    }
}

/// Converts byte offsets in a text into 1-based line and character column.
#[derive(Debug)]
pub(crate) struct LineIndex<'a> {
    text: &'a str,
    line_starts: Vec<usize>,
}

impl<'a> LineIndex<'a> {
    pub(crate) fn new(text: &'a str) -> Self {
        let line_starts = std::iter::once(0)
            .chain(text.match_indices('\n').map(|(i, _)| i + 1))
            .collect();
        LineIndex { text, line_starts }
    }

    /// `(line, column)` of a byte offset, both 1-based; offsets past the end clamp to it.
    pub(crate) fn locate(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let line = self.line_starts.partition_point(|&start| start <= offset);
        let start = self
            .line_starts
            .get(line.saturating_sub(1))
            .copied()
            .unwrap_or(0);
        let column = self
            .text
            .get(start..offset)
            .map_or(offset - start, |s| s.chars().count());
        (line, column + 1)
    }
}

/// Collects diagnostics for one file.
#[derive(Debug)]
pub(crate) struct Sink<'a> {
    file: &'a Path,
    lines: LineIndex<'a>,
    diagnostics: Vec<Diagnostic>,
}

impl<'a> Sink<'a> {
    pub(crate) fn new(file: &'a Path, text: &'a str) -> Self {
        Sink {
            file,
            lines: LineIndex::new(text),
            diagnostics: Vec::new(),
        }
    }

    /// Records a problem at the start of `span`.
    pub(crate) fn error(
        &mut self,
        span: &Range<usize>,
        key_path: &str,
        message: impl Into<String>,
    ) {
        let (line, column) = self.lines.locate(span.start);
        self.diagnostics.push(Diagnostic {
            file: self.file.to_owned(),
            line,
            column,
            key_path: key_path.to_owned(),
            message: message.into(),
        });
    }

    /// The 1-based line of a byte offset, for messages that refer to another definition.
    pub(crate) fn line_of(&self, span: &Range<usize>) -> usize {
        self.lines.locate(span.start).0
    }

    /// Adds diagnostics found in another file (a landmarks file).
    pub(crate) fn extend(&mut self, diagnostics: impl IntoIterator<Item = Diagnostic>) {
        self.diagnostics.extend(diagnostics);
    }

    /// How many problems have been recorded so far.
    pub(crate) fn error_count(&self) -> usize {
        self.diagnostics.len()
    }

    /// All diagnostics in file order, or `Ok` if there are none.
    pub(crate) fn finish(self) -> Result<(), ConfigError> {
        let mut diagnostics = self.diagnostics;
        if diagnostics.is_empty() {
            return Ok(());
        }
        // Stable: problems at the same position keep the order they were found in.
        diagnostics.sort_by(|a, b| (&a.file, a.line, a.column).cmp(&(&b.file, b.line, b.column)));
        Err(ConfigError::Invalid { diagnostics })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locates_offsets_as_one_based_line_and_character_column() {
        let text = "a = 1\nbé = 2\n";
        let lines = LineIndex::new(text);
        assert_eq!(lines.locate(0), (1, 1));
        assert_eq!(lines.locate(4), (1, 5));
        assert_eq!(lines.locate(6), (2, 1));
        // The second `=` is at byte 10; "é" before it is two bytes but one column.
        assert_eq!(lines.locate(10), (2, 4));
        assert_eq!(lines.locate(1000), (3, 1));
    }
}
