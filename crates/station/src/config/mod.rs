//! Fleet and scenario configuration: TOML in, a validated [`Scenario`] or located
//! [`ConfigErrors`] out. The reference is `docs/scenarios.md`.
//!
//! Two phases, as the house style asks: [`raw`] holds serde structs that mirror the files
//! (`deny_unknown_fields`, units in the key names), then the validation pass turns them into the types of
//! [`model`], which cannot hold an invalid state. Every error names the file, the TOML path,
//! line and column, what was given and what is allowed:
//!
//! ```text
//! scenarios/bad.toml:31:12: teams[0].goals_m[2]: goal outside the arena (given: [3.1, 0]; allowed: inside the geofence: x in [-2.5, 2.5] m, y in [-2.5, 2.5] m)
//! ```
//!
//! [`parse_fleet`] and [`parse_scenario`] are pure: text and a file name in. The scenario's
//! fleet file is fetched through a resolver closure, so tests and the binary decide where
//! files come from. [`load`] is the one function here that does IO: it reads a scenario and
//! its fleet file from disk, the fleet path taken relative to the scenario's folder.

mod budget;
mod error;
mod geometry;
pub mod model;
mod path;
pub mod raw;
mod validate;

use std::path::Path as FsPath;

pub use budget::{DEFAULT_CAPACITY_PPS, DongleBudget, INLINE_CAPACITY_PPS, default_capacity_pps};
pub use error::{ConfigError, ConfigErrors, ErrorKind};
pub use geometry::{Box3, Obstacle, Vec2};
pub use model::*;
pub use path::{Segment, TomlPath};

use error::Reporter;
use raw::{RawFleet, RawScenario};

/// A fleet file's text and the name errors should use for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetSource {
    /// File name for errors (e.g. the path joined to the scenario's folder).
    pub name: String,
    /// The file's text.
    pub text: String,
}

/// Parses and validates a fleet file.
pub fn parse_fleet(text: &str, file: &str) -> Result<Fleet, ConfigErrors> {
    let mut rep = Reporter::new(file, text);
    let raw: RawFleet = toml::from_str(text).map_err(|e| rep.toml_error(&e))?;
    match validate::fleet(&mut rep, &raw, &TomlPath::root(), file) {
        Some(f) => Ok(f),
        None => Err(ConfigErrors(rep.errors)),
    }
}

/// Parses and validates a scenario. `resolve` is called with the `fleet.file` value as
/// written, when there is one, and returns that file's text, or why it could not be read.
pub fn parse_scenario(
    text: &str,
    file: &str,
    resolve: &mut dyn FnMut(&str) -> Result<FleetSource, String>,
) -> Result<Scenario, ConfigErrors> {
    let mut rep = Reporter::new(file, text);
    let raw: RawScenario = toml::from_str(text).map_err(|e| rep.toml_error(&e))?;
    let fp = TomlPath::root().key("fleet");
    let f = &raw.fleet;
    let fleet = match (&f.file, f.types.is_some() || f.crazyflies.is_some()) {
        (Some(_), true) => {
            rep.push(
                &fp,
                ErrorKind::Combination,
                "fleet given twice",
                "both fleet.file and inline types/crazyflies",
                "either fleet.file or inline [fleet.types] and [[fleet.crazyflies]]",
            );
            None
        }
        (None, false) => {
            rep.push(
                &fp,
                ErrorKind::MissingKey,
                "no fleet",
                "an empty [fleet]",
                "fleet.file, or inline [fleet.types] and [[fleet.crazyflies]]",
            );
            None
        }
        (Some(path), false) => match resolve(path) {
            Ok(src) => match parse_fleet(&src.text, &src.name) {
                Ok(fleet) => Some(fleet),
                Err(errs) => {
                    rep.errors.extend(errs.0);
                    None
                }
            },
            Err(why) => {
                rep.push(
                    &fp.key("file"),
                    ErrorKind::Io,
                    format!("cannot read the fleet file: {why}"),
                    format!("\"{path}\""),
                    "a readable fleet file, relative to this scenario",
                );
                None
            }
        },
        (None, true) => {
            let inline = RawFleet {
                types: f.types.clone().unwrap_or_default(),
                crazyflies: f.crazyflies.clone().unwrap_or_default(),
            };
            validate::fleet(&mut rep, &inline, &fp, file)
        }
    };
    let Some(fleet) = fleet else {
        return Err(ConfigErrors(rep.errors));
    };
    match validate::scenario(&mut rep, &raw, file, fleet) {
        Some(s) if rep.errors.is_empty() => Ok(s),
        _ => Err(ConfigErrors(rep.errors)),
    }
}

/// Reads a scenario file and the fleet file it names (relative to the scenario's folder)
/// through `read`, then parses and validates both. The library does no file IO itself: the
/// binary passes `std::fs::read_to_string`, a test may serve files from memory.
pub fn load(
    path: &FsPath,
    read: &mut dyn FnMut(&FsPath) -> std::io::Result<String>,
) -> Result<Scenario, ConfigErrors> {
    let file = path.display().to_string();
    let text = read(path).map_err(|e| ConfigError {
        file: file.clone(),
        path: TomlPath::root(),
        line: 1,
        column: 1,
        kind: ErrorKind::Io,
        message: format!("cannot read the scenario: {e}"),
        given: format!("\"{file}\""),
        allowed: "a readable TOML file".into(),
    })?;
    let dir = path.parent().map(FsPath::to_path_buf).unwrap_or_default();
    let mut resolve = |rel: &str| {
        let p = dir.join(rel);
        read(&p)
            .map(|text| FleetSource {
                name: p.display().to_string(),
                text,
            })
            .map_err(|e| format!("{}: {e}", p.display()))
    };
    parse_scenario(&text, &file, &mut resolve)
}
