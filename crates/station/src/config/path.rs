//! TOML paths (`teams[1].goals_m[2]`) and locating them in the source text.

use std::fmt;
use std::ops::Range;

use toml::Spanned;
use toml::de::{DeTable, DeValue};

/// One step of a [`TomlPath`]: a table key or an array index.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Segment {
    /// A key of a table.
    Key(String),
    /// A zero-based index into an array.
    Index(usize),
}

/// Where a value sits in a TOML document, written as in the docs: `teams[1].goals_m[2]`.
///
/// The empty path is the document itself and prints as `(document)`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash)]
pub struct TomlPath(Vec<Segment>);

impl TomlPath {
    /// The document itself.
    pub fn root() -> TomlPath {
        TomlPath(Vec::new())
    }

    /// This path followed by a key.
    pub fn key(&self, key: &str) -> TomlPath {
        let mut p = self.clone();
        p.0.push(Segment::Key(key.to_owned()));
        p
    }

    /// This path followed by an array index.
    pub fn index(&self, i: usize) -> TomlPath {
        let mut p = self.clone();
        p.0.push(Segment::Index(i));
        p
    }

    /// The steps, outermost first.
    pub fn segments(&self) -> &[Segment] {
        &self.0
    }

    /// Parses the display form back (`a.b[2].c`); used by tests and by callers that name
    /// paths in text. Keys are bare (letters, digits, `_`, `-`).
    pub fn parse(s: &str) -> Option<TomlPath> {
        let mut p = TomlPath::root();
        if s.is_empty() || s == "(document)" {
            return Some(p);
        }
        for part in s.split('.') {
            let (key, mut rest) = match part.find('[') {
                Some(i) => part.split_at(i),
                None => (part, ""),
            };
            if key.is_empty() {
                return None;
            }
            p = p.key(key);
            while !rest.is_empty() {
                let close = rest.find(']')?;
                let n: usize = rest.get(1..close)?.parse().ok()?;
                p = p.index(n);
                rest = rest.get(close + 1..)?;
                if !rest.is_empty() && !rest.starts_with('[') {
                    return None;
                }
            }
        }
        Some(p)
    }
}

impl fmt::Display for TomlPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return f.write_str("(document)");
        }
        for (i, s) in self.0.iter().enumerate() {
            match s {
                Segment::Key(k) if i == 0 => f.write_str(k)?,
                Segment::Key(k) => write!(f, ".{k}")?,
                Segment::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

/// A parsed document kept beside its text, to turn byte offsets and paths into line:column.
pub(crate) struct SourceMap<'a> {
    text: &'a str,
    root: Option<Spanned<DeTable<'a>>>,
}

impl<'a> SourceMap<'a> {
    /// Indexes `text`; a document that does not parse still maps offsets to line:column.
    pub(crate) fn new(text: &'a str) -> SourceMap<'a> {
        SourceMap {
            text,
            root: DeTable::parse(text).ok(),
        }
    }

    /// 1-based line and column (in characters) of a byte offset, clamped to the text.
    pub(crate) fn line_col(&self, offset: usize) -> (usize, usize) {
        let mut offset = offset.min(self.text.len());
        while !self.text.is_char_boundary(offset) {
            offset -= 1;
        }
        let before = self.text.get(..offset).unwrap_or("");
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        let column = before.get(line_start..).map_or(0, |s| s.chars().count()) + 1;
        (line, column)
    }

    /// Byte span of the value at `path`, or of its deepest ancestor that exists (a missing key
    /// is reported where its table is). The document start when nothing matches.
    pub(crate) fn span_of(&self, path: &TomlPath) -> Range<usize> {
        let Some(root) = &self.root else { return 0..0 };
        let mut best = 0..0;
        let mut table: Option<&DeTable<'a>> = Some(root.get_ref());
        let mut value: Option<&Spanned<DeValue<'a>>> = None;
        for seg in path.segments() {
            let next = match (seg, table, value.map(|v| v.get_ref())) {
                (Segment::Key(k), Some(t), _) => t.get(k.as_str()),
                (Segment::Key(k), None, Some(DeValue::Table(t))) => t.get(k.as_str()),
                (Segment::Index(i), None, Some(DeValue::Array(a))) => a.get(*i),
                _ => None,
            };
            let Some(next) = next else { break };
            best = next.span();
            table = None;
            value = Some(next);
        }
        best
    }

    /// Line and column of the value at `path` (see [`SourceMap::span_of`]).
    pub(crate) fn locate(&self, path: &TomlPath) -> (usize, usize) {
        self.line_col(self.span_of(path).start)
    }

    /// The deepest path whose key or value span contains `offset`.
    pub(crate) fn path_at(&self, offset: usize) -> TomlPath {
        let Some(root) = &self.root else {
            return TomlPath::root();
        };
        let mut best: (usize, TomlPath) = (usize::MAX, TomlPath::root());
        search_table(root.get_ref(), &TomlPath::root(), offset, &mut best);
        best.1
    }
}

fn contains(span: &Range<usize>, offset: usize) -> bool {
    span.start <= offset && (offset < span.end || span.start == span.end)
}

/// Walks every node (tables from headers have spans that cover only the header, so children
/// are searched whether or not the parent contains the offset); the smallest match wins.
fn search_table(t: &DeTable<'_>, at: &TomlPath, offset: usize, best: &mut (usize, TomlPath)) {
    for (k, v) in t.iter() {
        let path = at.key(k.get_ref());
        for span in [k.span(), v.span()] {
            if contains(&span, offset) && span.len() <= best.0 {
                *best = (span.len(), path.clone());
            }
        }
        search_value(v.get_ref(), &path, offset, best);
    }
}

fn search_value(v: &DeValue<'_>, at: &TomlPath, offset: usize, best: &mut (usize, TomlPath)) {
    match v {
        DeValue::Table(t) => search_table(t, at, offset, best),
        DeValue::Array(a) => {
            for (i, e) in a.iter().enumerate() {
                let path = at.index(i);
                let span = e.span();
                if contains(&span, offset) && span.len() <= best.0 {
                    *best = (span.len(), path.clone());
                }
                search_value(e.get_ref(), &path, offset, best);
            }
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOC: &str = "name = \"x\"\n[arena]\nx_m = [-2.5, 2.5]\n\n[[teams]]\nmembers = [\"cf1\"]\n\n[[teams]]\nmembers = [\"cf2\", \"cf3\"]\ngoals_m = [[0.0, 1.0], [2.0, 3.0]]\n";

    fn p(s: &str) -> TomlPath {
        TomlPath::parse(s).unwrap_or_default()
    }

    #[test]
    fn paths_print_and_parse_back() {
        let path = TomlPath::root()
            .key("teams")
            .index(1)
            .key("goals_m")
            .index(2);
        assert_eq!(path.to_string(), "teams[1].goals_m[2]");
        assert_eq!(TomlPath::parse("teams[1].goals_m[2]"), Some(path));
        assert_eq!(TomlPath::root().to_string(), "(document)");
        assert_eq!(TomlPath::parse("a[1]x"), None);
        assert_eq!(TomlPath::parse("a..b"), None);
    }

    #[test]
    fn locates_nested_values_by_path() {
        let map = SourceMap::new(DOC);
        assert_eq!(map.locate(&p("teams[1].goals_m[1]")), (10, 24));
        assert_eq!(map.locate(&p("teams[1].members[0]")), (9, 12));
        assert_eq!(map.locate(&p("arena.x_m")), (3, 7));
        // A missing key is reported at its deepest existing ancestor.
        assert_eq!(map.locate(&p("teams[1].starts_m")), (8, 1));
        assert_eq!(map.locate(&p("nothing.here")), (1, 1));
    }

    #[test]
    fn finds_the_path_at_an_offset() {
        let map = SourceMap::new(DOC);
        let off = DOC.find("2.0, 3.0").unwrap_or(0);
        assert_eq!(map.path_at(off).to_string(), "teams[1].goals_m[1][0]");
        let off = DOC.find("x_m").unwrap_or(0);
        assert_eq!(map.path_at(off).to_string(), "arena.x_m");
    }

    #[test]
    fn line_col_counts_characters_and_clamps() {
        let map = SourceMap::new("a = \"é\"\nb = 1\n");
        assert_eq!(map.line_col(0), (1, 1));
        assert_eq!(map.line_col(9), (2, 1));
        assert_eq!(map.line_col(1000), (3, 1));
        assert_eq!(map.line_col(6), (1, 6));
    }
}
