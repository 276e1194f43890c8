//! Configuration errors: each names the file, the TOML path, line and column, what was given
//! and what is allowed.

use std::fmt;

use thiserror::Error;

use super::path::{SourceMap, TomlPath};

/// What kind of mistake an error reports (for callers that branch on it; the text says more).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The file could not be read.
    Io,
    /// Not TOML at all (unclosed table, bad string, ...).
    Syntax,
    /// A key the schema does not have.
    UnknownKey,
    /// A key with the wrong unit suffix (`speed_kmh` where `speed_mps` is expected).
    WrongUnit,
    /// A value of the wrong type (a string where a number is expected, ...).
    WrongType,
    /// A required key is missing.
    MissingKey,
    /// A value outside its allowed range (negative, zero, not finite, too large, ...).
    OutOfRange,
    /// A name that refers to nothing (unknown Crazyflie, type, dongle, ...).
    UnknownName,
    /// A name used twice where it must be unique.
    Duplicate,
    /// Two agents start (or end) closer than the safety bound allows.
    Overlap,
    /// A position or shape outside the arena or geofence, or inside an obstacle.
    Outside,
    /// Settings that are each valid but make no sense together.
    Combination,
    /// A goal the mode's planner cannot reach from the start.
    Unreachable,
    /// A SOLE channel closed by obstacles.
    PinchedChannel,
    /// A dongle that cannot carry the traffic the scenario needs.
    RadioBudget,
}

/// One configuration error, located in its file.
///
/// Displays as `FILE:LINE:COLUMN: PATH: MESSAGE (given: ...; allowed: ...)`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{file}:{line}:{column}: {path}: {message} (given: {given}; allowed: {allowed})")]
pub struct ConfigError {
    /// The file, as named by the caller (the scenario, or the fleet file it refers to).
    pub file: String,
    /// Where in the document, e.g. `teams[1].goals_m[2]`.
    pub path: TomlPath,
    /// 1-based line of the offending value (or of its nearest enclosing table).
    pub line: usize,
    /// 1-based column, in characters.
    pub column: usize,
    /// What kind of mistake this is.
    pub kind: ErrorKind,
    /// What is wrong, in a few words.
    pub message: String,
    /// What the file gave.
    pub given: String,
    /// What would have been accepted.
    pub allowed: String,
}

/// Every error found in a scenario (never empty), in document order of discovery.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl ConfigErrors {
    /// The errors.
    pub fn errors(&self) -> &[ConfigError] {
        &self.0
    }

    /// The first error of a kind, if any.
    pub fn find(&self, kind: ErrorKind) -> Option<&ConfigError> {
        self.0.iter().find(|e| e.kind == kind)
    }
}

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("\n")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        ConfigErrors(vec![e])
    }
}

/// Collects located errors for one file.
pub(crate) struct Reporter<'a> {
    file: String,
    map: SourceMap<'a>,
    pub(crate) errors: Vec<ConfigError>,
}

impl<'a> Reporter<'a> {
    pub(crate) fn new(file: &str, text: &'a str) -> Reporter<'a> {
        Reporter {
            file: file.to_owned(),
            map: SourceMap::new(text),
            errors: Vec::new(),
        }
    }

    /// Records an error at `path`.
    pub(crate) fn push(
        &mut self,
        path: &TomlPath,
        kind: ErrorKind,
        message: impl Into<String>,
        given: impl Into<String>,
        allowed: impl Into<String>,
    ) {
        let (line, column) = self.map.locate(path);
        self.errors.push(ConfigError {
            file: self.file.clone(),
            path: path.clone(),
            line,
            column,
            kind,
            message: message.into(),
            given: given.into(),
            allowed: allowed.into(),
        });
    }

    /// Turns a serde/TOML error into a located error with its kind, path, given and allowed.
    pub(crate) fn toml_error(&self, e: &toml::de::Error) -> ConfigError {
        let span = e.span().unwrap_or(0..0);
        let (line, column) = self.map.line_col(span.start);
        let path = self.map.path_at(span.start);
        let (kind, message, given, allowed) = classify(e.message(), &path);
        ConfigError {
            file: self.file.clone(),
            path,
            line,
            column,
            kind,
            message,
            given,
            allowed,
        }
    }
}

/// Text between the first pair of backticks after `after`, and what follows it.
fn backticked<'m>(msg: &'m str, after: &str) -> Option<(&'m str, &'m str)> {
    let rest = msg.strip_prefix(after)?;
    let rest = rest.strip_prefix('`')?;
    let end = rest.find('`')?;
    Some((rest.get(..end)?, rest.get(end + 1..)?))
}

/// The unit suffix of a key (`speed_mps` -> (`speed`, `mps`)), when it has one.
fn unit_split(key: &str) -> Option<(&str, &str)> {
    let (stem, unit) = key.rsplit_once('_')?;
    const UNITS: &[&str] = &[
        "m", "mm", "cm", "km", "s", "ms", "us", "min", "h", "mps", "kmh", "mph", "hz", "khz",
        "deg", "rad", "v", "mv", "pps", "ratio", "pct", "percent", "ft", "in",
    ];
    UNITS
        .contains(&unit.to_ascii_lowercase().as_str())
        .then_some((stem, unit))
}

type Classified = (ErrorKind, String, String, String);

fn classify(msg: &str, path: &TomlPath) -> Classified {
    let first_line = msg.lines().next().unwrap_or(msg);
    if let Some((key, rest)) = backticked(first_line, "unknown field ") {
        let allowed = rest
            .trim_start_matches(", expected ")
            .trim_start_matches("one of ");
        let allowed_keys: Vec<&str> = allowed
            .split(", ")
            .map(|s| s.trim_matches('`'))
            .filter(|s| !s.is_empty())
            .collect();
        // Same stem, different unit: the user meant this key in other units.
        if let Some((stem, _)) = unit_split(key) {
            if let Some(right) = allowed_keys
                .iter()
                .find(|k| unit_split(k).is_some_and(|(s, _)| s == stem))
            {
                return (
                    ErrorKind::WrongUnit,
                    format!("wrong unit: this key is `{right}`, in the unit its suffix names"),
                    format!("`{key}`"),
                    format!("`{right}`"),
                );
            }
        }
        let allowed = if allowed.is_empty() {
            "no keys here".to_owned()
        } else {
            allowed.to_owned()
        };
        return (
            ErrorKind::UnknownKey,
            "unknown key".into(),
            format!("`{key}`"),
            allowed,
        );
    }
    if let Some((key, _)) = backticked(first_line, "missing field ") {
        return (
            ErrorKind::MissingKey,
            format!("missing key `{key}`"),
            "nothing".into(),
            format!("`{key}` must be given"),
        );
    }
    if let Some((variant, rest)) = backticked(first_line, "unknown variant ") {
        let allowed = rest
            .trim_start_matches(", expected ")
            .trim_start_matches("one of ");
        return (
            ErrorKind::WrongType,
            "unknown value".into(),
            format!("`{variant}`"),
            allowed.into(),
        );
    }
    if let Some(rest) = first_line.strip_prefix("invalid type: ") {
        let (given, expected) = rest
            .split_once(", expected ")
            .unwrap_or((rest, "another type"));
        let mut message = "wrong type".to_owned();
        if given.starts_with("string")
            && (expected.starts_with('f') || expected.starts_with('u') || expected.starts_with('i'))
        {
            message.push_str(": numbers carry no unit, the unit is in the key's name");
        }
        return (
            ErrorKind::WrongType,
            message,
            given.into(),
            describe_expected(expected, path),
        );
    }
    if let Some(rest) = first_line.strip_prefix("invalid value: ") {
        let (given, expected) = rest
            .split_once(", expected ")
            .unwrap_or((rest, "another value"));
        return (
            ErrorKind::OutOfRange,
            "invalid value".into(),
            given.into(),
            describe_expected(expected, path),
        );
    }
    if let Some(rest) = first_line.strip_prefix("invalid length ") {
        let (given, expected) = rest
            .split_once(", expected ")
            .unwrap_or((rest, "another length"));
        return (
            ErrorKind::WrongType,
            "wrong number of elements".into(),
            format!("{given} elements"),
            expected.into(),
        );
    }
    (
        ErrorKind::Syntax,
        first_line.to_owned(),
        "text that is not valid TOML here".into(),
        "TOML 1.0".into(),
    )
}

fn describe_expected(expected: &str, _path: &TomlPath) -> String {
    match expected {
        "f64" => "a number".into(),
        "u32" | "u64" | "u8" | "u16" => "a non-negative integer".into(),
        "i64" => "an integer".into(),
        "a boolean" => "true or false".into(),
        other => other.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_suffix_mistakes_are_told_apart_from_unknown_keys() {
        let p = TomlPath::root();
        let (kind, _, given, allowed) = classify(
            "unknown field `speed_kmh`, expected one of `speed_mps`, `n`",
            &p,
        );
        assert_eq!(
            (kind, given.as_str(), allowed.as_str()),
            (ErrorKind::WrongUnit, "`speed_kmh`", "`speed_mps`")
        );
        let (kind, _, given, allowed) =
            classify("unknown field `sped_mps`, expected `speed_mps`", &p);
        assert_eq!(
            (kind, given.as_str(), allowed.as_str()),
            (ErrorKind::UnknownKey, "`sped_mps`", "`speed_mps`")
        );
    }

    #[test]
    fn type_errors_say_what_was_given_and_allowed() {
        let p = TomlPath::root();
        let (kind, msg, given, allowed) =
            classify("invalid type: string \"0.4 m\", expected f64", &p);
        assert_eq!(kind, ErrorKind::WrongType);
        assert!(msg.contains("the unit is in the key's name"), "{msg}");
        assert_eq!(
            (given.as_str(), allowed.as_str()),
            ("string \"0.4 m\"", "a number")
        );
        let (kind, _, given, _) = classify("something else entirely", &p);
        assert_eq!(
            (kind, given.as_str()),
            (ErrorKind::Syntax, "text that is not valid TOML here")
        );
    }
}
