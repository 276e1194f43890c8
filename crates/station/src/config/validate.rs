//! Phase two: raw structs to validated types. Every check records a located error and goes
//! on, so one run reports everything it can.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};

use streamline_core::FrameTransform;
use streamline_crtp::radio_types::{Address, DataRate};
use streamline_crtp::uri::LinkUri;

use super::budget::{self, Rates};
use super::error::{ErrorKind, Reporter};
use super::geometry::{Box3, Obstacle, Vec2, signed_area2};
use super::model::*;
use super::path::TomlPath;
use super::raw::*;

fn sole_point(v: Vec2) -> streamline_flow::sole::Point {
    streamline_flow::sole::Point::new(v.x, v.y)
}

/// Builds a rectangle-like obstacle from its centre, width and height (metres).
type MakeBoxed = fn(Vec2, f64, f64) -> Obstacle;

/// Upper bound of a 1S LiPo (high-voltage cells charge to 4.35 V), volts.
const MAX_CELL_V: f64 = 4.35;
/// Longest mission accepted, seconds: a Crazyflie 2.1 flies about 7 minutes on its stock
/// battery, so an hour can only be a typo.
const MAX_DURATION_S: f64 = 3600.0;
/// How far a polygon's centroid may sit from its row's ordinate, metres.
const ROW_TOLERANCE_M: f64 = 0.01;
/// Sampling step of the channel-width check, metres.
const CHANNEL_STEP_M: f64 = 0.005;
/// Most samples per channel-width check (a 50 m arena at the finest step).
const MAX_CHANNEL_SAMPLES: usize = 10_000;

/// The physical range of a number: `lo <= v <= hi` (`lo < v` when `lo_open`), in `unit`, and
/// why the range is what it is. docs/scenarios.md lists each in its table's "allowed" column;
/// upper bounds on safeguards keep a value from turning the safeguard off.
pub(crate) struct Bounds {
    lo: f64,
    lo_open: bool,
    hi: f64,
    unit: &'static str,
    why: &'static str,
}

impl Bounds {
    const fn closed(lo: f64, hi: f64, unit: &'static str, why: &'static str) -> Bounds {
        Bounds {
            lo,
            lo_open: false,
            hi,
            unit,
            why,
        }
    }

    const fn positive(hi: f64, unit: &'static str, why: &'static str) -> Bounds {
        Bounds {
            lo: 0.0,
            lo_open: true,
            hi,
            unit,
            why,
        }
    }

    fn allowed(&self) -> String {
        let op = if self.lo_open { "<" } else { "<=" };
        format!("{} {op} value <= {} {}", self.lo, self.hi, self.unit)
            .trim_end()
            .to_owned()
    }
}

/// Largest coordinate anywhere, metres: far beyond any motion-capture volume.
const MAX_COORD_M: f64 = 1000.0;
/// Largest horizontal side of the arena or geofence, metres (a large motion-capture hall).
const MAX_SPAN_XY_M: f64 = 100.0;
/// Largest vertical side of the arena or geofence, metres.
const MAX_SPAN_Z_M: f64 = 20.0;
/// Lowest battery critical voltage, volts: below 3.0 V a LiPo cell is damaged, and the
/// firmware's own critical threshold was 3.0 V.
const MIN_CELL_V: f64 = 3.0;
/// Most SOLE obstacles in one scenario, and rows: every channel check and mesh visits each.
const MAX_OBSTACLES: usize = 64;
/// Most SOLE obstacle rows.
const MAX_ROWS: usize = 16;
/// Most waypoints of one non-cooperative path.
const MAX_WAYPOINTS: usize = 1000;

const ETA: Bounds = Bounds::positive(
    0.5,
    "m",
    "a tracking error bound beyond 0.5 m leaves no room for a swarm in a lab",
);
const MU: Bounds = Bounds::positive(
    0.5,
    "m",
    "a Crazyflie with prop guards is about 0.07 m in radius, a Brushless about 0.1 m",
);
const SPEED_LIMIT: Bounds = Bounds::positive(
    3.0,
    "m/s",
    "faster than 3 m/s a Crazyflie swarm cannot stop within a lab arena",
);
const MOCAP_STALE: Bounds = Bounds::positive(
    0.5,
    "s",
    "a Crazyflie flying on its IMU alone drifts decimetres in half a second, so older poses must count as stale",
);
const LINK_LOSS: Bounds = Bounds::closed(
    0.05,
    0.5,
    "s",
    "at least five 10 ms setpoint ticks (one lost packet is not a lost link), at most the firmware's 500 ms level-out (protocol reference §5), after which the Crazyflie drifts",
);
const TRACKING_LIMIT: Bounds = Bounds::positive(
    1.0,
    "m",
    "an agent 1 m off its plan has failed; a larger limit turns failure detection off",
);
const MOCAP_RATE: Bounds = Bounds::closed(
    10.0,
    2000.0,
    "Hz",
    "motion-capture systems stream 100 to 360 Hz, a few up to 2000 Hz",
);
const UNICAST_LATENCY: Bounds = Bounds::positive(
    0.5,
    "s",
    "a round trip slower than the firmware's 500 ms level-out means the link is gone; a larger threshold never warns",
);
const TAKEOFF: Bounds = Bounds::positive(
    30.0,
    "s",
    "a take-off or landing longer than 30 s wastes the battery the mission needs",
);
const GOAL_TOLERANCE: Bounds =
    Bounds::positive(1.0, "m", "a goal more than 1 m away is not reached");
const START_TOLERANCE: Bounds = Bounds::positive(
    0.5,
    "m",
    "a Crazyflie 0.5 m from its start is not where the scenario says (swapped bodies stand a start spacing apart)",
);
const LAYER_GAMMA: Bounds = Bounds::closed(
    0.1,
    50.0,
    "1/s",
    "the separation layer's barrier gain: below 0.1 /s it brakes pairs metres apart, above 50 /s a 10 ms tick breaks its guarantee (gamma dt <= 1) or comes close to",
);
const LAYER_MARGIN: Bounds = Bounds::closed(
    0.0,
    0.5,
    "m",
    "the separation layer's margin for tracking error: beyond 0.5 m it keeps a lab's swarm metres apart",
);
const ACK_RATE: Bounds = Bounds::closed(
    0.5,
    1.0,
    "",
    "a warning threshold on the fraction of packets acknowledged; below one half it would not warn before the link is lost",
);
const MIN_ALTITUDE_M: f64 = 0.2;
const HEADING: Bounds = Bounds::closed(-360.0, 360.0, "deg", "one turn either way");
const EXCLUSION_MAX_M: f64 = 5.0;
const DELTA: Bounds = Bounds::positive(
    5.0,
    "m",
    "the look-ahead box's half-width, at most half a large arena",
);
const DT: Bounds = Bounds::closed(
    0.01,
    5.0,
    "s",
    "at least one 10 ms control tick, at most a few seconds of look-ahead per step",
);
const TIME_HORIZON: Bounds = Bounds::positive(
    10.0,
    "s",
    "ORCA's horizon: beyond 10 s every agent in the arena constrains every other",
);
const NEIGHBOR_DISTANCE: Bounds = Bounds::positive(100.0, "m", "at most the largest arena side");
const MIN_SPEED_MPS: f64 = 0.01;
const MAX_N_TAU: u32 = 100;
const MAX_NODES_ALONG: u32 = 401;
const MAX_NODES_ACROSS: u32 = 101;
const MAX_POSE_REPEATS: u32 = 10;
const MAX_COMMAND_REPEATS: u32 = 50;
const SETPOINT_RATE: Bounds = Bounds::closed(
    2.0,
    1000.0,
    "Hz",
    "the firmware levels out after 500 ms without a setpoint; a dongle carries at most about 1000 transfers per second",
);
const POSE_RATE: Bounds = Bounds::closed(
    10.0,
    1000.0,
    "Hz",
    "below 10 Hz the onboard estimator drifts between poses; a dongle carries at most about 1000 transfers per second",
);
const POLL_RATE: Bounds = Bounds::closed(
    0.0,
    1000.0,
    "Hz",
    "a dongle carries at most about 1000 transfers per second",
);
const CAPACITY: Bounds = Bounds::positive(
    2000.0,
    "transfers/s",
    "one USB transfer takes about 1 ms (the Crazyradio 2.0 inline mode measured about 1370 per second); a larger capacity turns the radio budget off",
);
const LOSS_RATIO: Bounds = Bounds::closed(
    0.0,
    0.5,
    "",
    "a simulated link or mocap losing more than half its packets or frames fails every flight",
);
const MOCAP_NOISE: Bounds = Bounds::closed(
    0.0,
    0.1,
    "m",
    "motion capture is millimetre-accurate; 0.1 m of noise already trips the tracking limit",
);
const MOCAP_LATENCY: Bounds = Bounds::closed(
    0.0,
    0.1,
    "s",
    "motion-capture latency is a few milliseconds; 0.1 s is ten frames late",
);
const SIM_MOCAP_RATE: Bounds = Bounds::closed(
    10.0,
    1000.0,
    "Hz",
    "motion-capture systems stream 100 to 360 Hz; each simulated frame costs a dry run time",
);
const OBSTACLE_SIZE: Bounds =
    Bounds::positive(MAX_SPAN_XY_M, "m", "at most the largest arena side");
const COORD: Bounds = Bounds::closed(
    -MAX_COORD_M,
    MAX_COORD_M,
    "m",
    "far beyond any motion-capture volume",
);

fn fmt_m(v: f64) -> String {
    format!("{v:?} m")
}

fn fmt_xy(p: Vec2) -> String {
    format!("[{:?}, {:?}]", p.x, p.y)
}

/// Number checks that record an error and return `None` on failure.
impl Reporter<'_> {
    fn finite(&mut self, path: &TomlPath, v: f64) -> Option<f64> {
        if v.is_finite() {
            Some(v)
        } else {
            self.push(
                path,
                ErrorKind::OutOfRange,
                "not a finite number",
                v.to_string(),
                "a finite number",
            );
            None
        }
    }

    fn positive(&mut self, path: &TomlPath, v: f64, unit: &str) -> Option<f64> {
        let v = self.finite(path, v)?;
        if v > 0.0 {
            Some(v)
        } else {
            self.push(
                path,
                ErrorKind::OutOfRange,
                "must be positive",
                format!("{v} {unit}").trim_end().to_owned(),
                format!("a number > 0 ({unit})"),
            );
            None
        }
    }

    fn non_negative(&mut self, path: &TomlPath, v: f64, unit: &str) -> Option<f64> {
        let v = self.finite(path, v)?;
        if v >= 0.0 {
            Some(v)
        } else {
            self.push(
                path,
                ErrorKind::OutOfRange,
                "must not be negative",
                format!("{v} {unit}"),
                format!("a number >= 0 ({unit})"),
            );
            None
        }
    }

    /// `v` within `r`, or an error saying what the bound is for.
    fn within(&mut self, path: &TomlPath, v: f64, r: &Bounds) -> Option<f64> {
        let v = self.finite(path, v)?;
        let above = if r.lo_open { v > r.lo } else { v >= r.lo };
        if above && v <= r.hi {
            Some(v)
        } else {
            self.push(
                path,
                ErrorKind::OutOfRange,
                format!("out of range: {}", r.why),
                // Debug keeps 1e300 and 1e-9 short (Display writes every digit).
                format!("{v:?} {}", r.unit).trim_end().to_owned(),
                r.allowed(),
            );
            None
        }
    }

    /// An optional value within `r`; `default` when absent (or, with the error recorded, wrong).
    fn opt_within(&mut self, path: &TomlPath, v: Option<f64>, default: f64, r: &Bounds) -> f64 {
        match v {
            Some(v) => self.within(path, v, r).unwrap_or(default),
            None => default,
        }
    }

    /// A count in `lo..=hi`, or an error saying what the bound is for.
    fn count_within(&mut self, path: &TomlPath, v: u32, lo: u32, hi: u32, why: &str) -> u32 {
        if (lo..=hi).contains(&v) {
            v
        } else {
            self.push(
                path,
                ErrorKind::OutOfRange,
                format!("out of range: {why}"),
                v.to_string(),
                format!("an integer from {lo} to {hi}"),
            );
            v.clamp(lo, hi)
        }
    }

    fn xy(&mut self, path: &TomlPath, p: [f64; 2]) -> Option<Vec2> {
        let x = self.finite(path, p[0])?;
        let y = self.finite(path, p[1])?;
        Some(Vec2::new(x, y))
    }
}

/// Where a Crazyflie is on the air: two fleet entries with the same one are the same
/// Crazyflie, whichever dongle they name (radio: channel, rate and address; UDP: host and port).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum AirKey {
    Radio(u8, DataRate, Address),
    Udp(String, u16),
}

/// A parsed link: what the model keeps and where it is on the air.
struct Parsed {
    link: Link,
    air: AirKey,
}

/// The id a Crazyflie has in packed external-pose broadcasts: the last byte of its radio
/// address (firmware `crtp_localization_service.c` `my_id`, protocol reference §4.6); `None`
/// for a UDP link, whose simulator gives agent `i` the address ending in `i + 1`.
fn radio_packed_id(link: &Link) -> Option<u8> {
    match link.uri().parse::<LinkUri>() {
        Ok(LinkUri::Radio(r)) => Some(r.address().last_byte()),
        _ => None,
    }
}

/// Parses a URI with the radio crate's grammar (`streamline_crtp::uri`, re-exported by
/// `streamline-radio`), so whatever validates here is what `fly` opens.
fn check_link(rep: &mut Reporter<'_>, path: &TomlPath, uri: &str) -> Option<Parsed> {
    const ALLOWED: &str = "radio://DONGLE/CHANNEL[/RATE[/ADDRESS]][?OPTIONS] (channel 0..=125, rate 250K, 1M or 2M, address 1 to 10 hex digits) or udp://HOST[:PORT] (port 1..=65535)";
    match uri.parse::<LinkUri>() {
        Ok(LinkUri::Radio(r)) => {
            // The dongle part as written: `[[radio.dongles]]` entries name it the same way.
            let rest = uri.split_once("://").map_or("", |(_, r)| r);
            let dongle = rest.split(['/', '?']).next().unwrap_or("").to_owned();
            Some(Parsed {
                link: Link::Radio {
                    uri: uri.to_owned(),
                    dongle,
                },
                air: AirKey::Radio(r.channel(), r.rate(), r.address()),
            })
        }
        Ok(LinkUri::Udp(u)) => Some(Parsed {
            link: Link::Udp {
                uri: uri.to_owned(),
            },
            air: AirKey::Udp(u.host().to_owned(), u.port()),
        }),
        Err(e) => {
            rep.push(
                path,
                ErrorKind::OutOfRange,
                format!("not a Crazyflie URI: {}", e.kind),
                format!("\"{uri}\""),
                ALLOWED,
            );
            None
        }
    }
}

/// Validates a fleet (from its own file, `base` the root, or inline under `fleet`).
pub(crate) fn fleet(
    rep: &mut Reporter<'_>,
    raw: &RawFleet,
    base: &TomlPath,
    file: &str,
) -> Option<Fleet> {
    let before = rep.errors.len();
    let mut types = BTreeMap::new();
    for (name, t) in &raw.types {
        let p = base.key("types").key(name);
        let w = rep.finite(&p.key("battery_warning_v"), t.battery_warning_v);
        let c = rep.finite(&p.key("battery_critical_v"), t.battery_critical_v);
        if let (Some(w), Some(c)) = (w, c) {
            if !(MIN_CELL_V <= c && c < w && w <= MAX_CELL_V) {
                rep.push(
                    &p.key("battery_critical_v"),
                    ErrorKind::OutOfRange,
                    "battery voltages out of order",
                    format!("warning {w} V, critical {c} V"),
                    format!("{MIN_CELL_V} <= critical < warning <= {MAX_CELL_V} V (one LiPo cell)"),
                );
            }
            types.insert(
                name.clone(),
                CfType {
                    description: t.description.clone(),
                    battery_warning_v: w,
                    battery_critical_v: c,
                },
            );
        }
    }
    let mut crazyflies = Vec::new();
    let mut ids: HashMap<&str, usize> = HashMap::new();
    let mut bodies: HashMap<String, usize> = HashMap::new();
    let mut air: HashMap<AirKey, usize> = HashMap::new();
    for (i, cf) in raw.crazyflies.iter().enumerate() {
        let p = base.key("crazyflies").index(i);
        if cf.id.is_empty()
            || !cf
                .id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            rep.push(
                &p.key("id"),
                ErrorKind::OutOfRange,
                "bad Crazyflie id",
                format!("\"{}\"", cf.id),
                "letters, digits, `_` and `-`, not empty",
            );
        }
        if let Some(first) = ids.insert(&cf.id, i) {
            rep.push(
                &p.key("id"),
                ErrorKind::Duplicate,
                "Crazyflie id used twice",
                format!("\"{}\"", cf.id),
                format!("a unique id (already used by crazyflies[{first}])"),
            );
        }
        let body = cf.rigid_body.clone().unwrap_or_else(|| cf.id.clone());
        if let Some(first) = bodies.insert(body.clone(), i) {
            rep.push(
                &p.key("rigid_body"),
                ErrorKind::Duplicate,
                "rigid-body name used twice",
                format!("\"{body}\""),
                format!("a unique name (already used by crazyflies[{first}])"),
            );
        }
        if !raw.types.contains_key(&cf.cf_type) {
            let known: Vec<String> = raw.types.keys().map(|k| format!("`{k}`")).collect();
            rep.push(
                &p.key("type"),
                ErrorKind::UnknownName,
                "unknown Crazyflie type",
                format!("`{}`", cf.cf_type),
                if known.is_empty() {
                    "a type defined under [types]".into()
                } else {
                    known.join(", ")
                },
            );
        }
        let pos_path = p.key("initial_position_m");
        let pos_ok = cf.initial_position_m.iter().all(|v| v.abs() <= MAX_COORD_M);
        if !pos_ok {
            rep.push(
                &pos_path,
                ErrorKind::OutOfRange,
                "not a position in the lab",
                format!("{:?}", cf.initial_position_m.0),
                format!("finite [x, y, z] in metres, each within +-{MAX_COORD_M}"),
            );
        }
        if let Some(parsed) = check_link(rep, &p.key("uri"), &cf.uri) {
            // A disabled entry never flies (a placeholder such as a simulator's), so only
            // enabled ones must not share a link.
            let first = if cf.enabled.unwrap_or(true) {
                air.insert(parsed.air.clone(), i)
            } else {
                None
            };
            if let Some(first) = first {
                rep.push(
                    &p.key("uri"),
                    ErrorKind::Duplicate,
                    "two enabled Crazyflies on one link: the same URI (or the same channel, rate and address on another dongle)",
                    format!("\"{}\"", cf.uri),
                    format!(
                        "a link of its own (crazyflies[{first}] uses \"{}\")",
                        raw.crazyflies.get(first).map_or("", |c| c.uri.as_str())
                    ),
                );
            }
            crazyflies.push(Crazyflie {
                id: cf.id.clone(),
                link: parsed.link,
                rigid_body: body,
                initial_position_m: cf.initial_position_m.0,
                cf_type: cf.cf_type.clone(),
                enabled: cf.enabled.unwrap_or(true),
            });
        }
    }
    (rep.errors.len() == before).then(|| Fleet {
        file: file.to_owned(),
        types,
        crazyflies,
    })
}

fn boxed(rep: &mut Reporter<'_>, path: &TomlPath, b: &RawBox) -> Option<Box3> {
    let mut ok = true;
    let mut min_m = [0.0; 3];
    let mut max_m = [0.0; 3];
    for (i, (axis, r)) in [("x_m", b.x_m.0), ("y_m", b.y_m.0), ("z_m", b.z_m.0)]
        .into_iter()
        .enumerate()
    {
        let p = path.key(axis);
        let max_span = if i == 2 { MAX_SPAN_Z_M } else { MAX_SPAN_XY_M };
        if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
            rep.push(
                &p,
                ErrorKind::OutOfRange,
                "not an interval",
                format!("[{}, {}]", r[0], r[1]),
                "[min, max] with min < max, metres",
            );
            ok = false;
        } else if r[0].abs() > MAX_COORD_M || r[1].abs() > MAX_COORD_M || r[1] - r[0] > max_span {
            rep.push(
                &p,
                ErrorKind::OutOfRange,
                "larger than any motion-capture volume",
                format!("[{:?}, {:?}] m", r[0], r[1]),
                format!(
                    "[min, max] metres, max - min <= {max_span} m, each within +-{MAX_COORD_M} m"
                ),
            );
            ok = false;
        }
        min_m[i] = r[0];
        max_m[i] = r[1];
    }
    ok.then_some(Box3 { min_m, max_m })
}

fn box_text(b: &Box3) -> String {
    format!(
        "x in [{}, {}] m, y in [{}, {}] m",
        b.min_m[0], b.max_m[0], b.min_m[1], b.max_m[1]
    )
}

/// A start or goal and where it was written.
struct Placed {
    at: TomlPath,
    p: Vec2,
    what: &'static str,
}

fn obstacles(
    rep: &mut Reporter<'_>,
    raw: &RawSole,
    arena: Option<&Box3>,
) -> Vec<(ObstacleRow, Vec<TomlPath>)> {
    let mut rows: Vec<(ObstacleRow, Vec<TomlPath>)> = Vec::new();
    let sp = TomlPath::root().key("sole");
    let count: usize = raw
        .rows
        .iter()
        .map(|r| r.rectangles.len() + r.diamonds.len() + r.circles.len() + r.polygons.len())
        .sum();
    // Every channel check and the mesh visit every obstacle: bounded, so check stays fast.
    if raw.rows.len() > MAX_ROWS || count > MAX_OBSTACLES {
        rep.push(
            &sp.key("rows"),
            ErrorKind::OutOfRange,
            "more obstacles than a SOLE map is checked for",
            format!("{} rows, {count} obstacles", raw.rows.len()),
            format!("at most {MAX_ROWS} rows and {MAX_OBSTACLES} obstacles"),
        );
        return rows;
    }
    let mut last_y = f64::NEG_INFINITY;
    for (j, row) in raw.rows.iter().enumerate() {
        let rp = TomlPath::root().key("sole").key("rows").index(j);
        let Some(y) = rep.within(&rp.key("y_m"), row.y_m, &COORD) else {
            continue;
        };
        if y <= last_y {
            rep.push(
                &rp.key("y_m"),
                ErrorKind::OutOfRange,
                "rows must go bottom to top",
                fmt_m(y),
                format!("a y_m above the previous row's {last_y} m"),
            );
        }
        last_y = y;
        if let Some(a) = arena {
            if !(a.min_m[1] < y && y < a.max_m[1]) {
                rep.push(
                    &rp.key("y_m"),
                    ErrorKind::Outside,
                    "row outside the arena",
                    fmt_m(y),
                    format!("{} < y_m < {} m", a.min_m[1], a.max_m[1]),
                );
            }
        }
        let mut shapes: Vec<(TomlPath, Option<Obstacle>)> = Vec::new();
        // Rectangles and diamonds share a layout (centre x on the row, width, height).
        let boxed: [(&str, &[RawRect], MakeBoxed); 2] = [
            (
                "rectangles",
                &row.rectangles,
                |center, width_m, height_m| Obstacle::Rectangle {
                    center,
                    width_m,
                    height_m,
                },
            ),
            ("diamonds", &row.diamonds, |center, width_m, height_m| {
                Obstacle::Diamond {
                    center,
                    width_m,
                    height_m,
                }
            }),
        ];
        for (key, items, make) in boxed {
            for (k, r) in items.iter().enumerate() {
                let p = rp.key(key).index(k);
                let x = rep.within(&p.key("x_m"), r.x_m, &COORD);
                let w = rep.within(&p.key("width_m"), r.width_m, &OBSTACLE_SIZE);
                let h = rep.within(&p.key("height_m"), r.height_m, &OBSTACLE_SIZE);
                let o = match (x, w, h) {
                    (Some(x), Some(w), Some(h)) => Some(make(Vec2::new(x, y), w, h)),
                    _ => None,
                };
                shapes.push((p, o));
            }
        }
        for (k, c) in row.circles.iter().enumerate() {
            let p = rp.key("circles").index(k);
            let x = rep.within(&p.key("x_m"), c.x_m, &COORD);
            let r = rep.within(&p.key("radius_m"), c.radius_m, &OBSTACLE_SIZE);
            let o = match (x, r) {
                (Some(x), Some(r)) => Some(Obstacle::Circle {
                    center: Vec2::new(x, y),
                    radius_m: r,
                }),
                _ => None,
            };
            shapes.push((p, o));
        }
        for (k, poly) in row.polygons.iter().enumerate() {
            let p = rp.key("polygons").index(k);
            let vp = p.key("vertices_m");
            let mut vs = Vec::new();
            for (n, v) in poly.vertices_m.iter().enumerate() {
                if let Some(v) = rep.xy(&vp.index(n), v.0) {
                    vs.push(v);
                }
            }
            if vs.len() != poly.vertices_m.len() {
                shapes.push((p, None));
                continue;
            }
            if vs.len() < 3 || signed_area2(&vs).abs() < 1e-9 {
                rep.push(
                    &vp,
                    ErrorKind::OutOfRange,
                    "degenerate polygon",
                    format!("{} vertices", vs.len()),
                    "at least 3 vertices enclosing a positive area",
                );
                shapes.push((p, None));
                continue;
            }
            let n = vs.len();
            // The planner's own rule (convex, at most its vertex count), so that what
            // validates is what `SolePlanner` builds.
            let pts: Vec<_> = vs.iter().map(|v| sole_point(*v)).collect();
            if let Err(why) = streamline_flow::sole::obstacles::check_polygon(&pts) {
                rep.push(
                    &vp,
                    ErrorKind::OutOfRange,
                    format!("not a polygon the SOLE planner accepts: {why}"),
                    format!("{n} vertices"),
                    format!(
                        "a convex polygon of 3 to {} vertices",
                        streamline_flow::sole::obstacles::MAX_POLYGON_VERTICES
                    ),
                );
                shapes.push((p, None));
                continue;
            }
            let o = Obstacle::Polygon { vertices: vs };
            let c = o.centroid();
            if (c.y - y).abs() > ROW_TOLERANCE_M {
                rep.push(
                    &vp,
                    ErrorKind::OutOfRange,
                    "polygon off its row",
                    format!("centroid y = {:.3} m", c.y),
                    format!("centroid within {ROW_TOLERANCE_M} m of the row's y_m = {y} m"),
                );
            }
            shapes.push((p, Some(o)));
        }
        let mut kept = Vec::new();
        let mut paths = Vec::new();
        for (p, o) in shapes {
            let Some(o) = o else { continue };
            if let Some(a) = arena {
                let (lo, hi) = o.bounds();
                if lo.x < a.min_m[0] || lo.y < a.min_m[1] || hi.x > a.max_m[0] || hi.y > a.max_m[1]
                {
                    rep.push(
                        &p,
                        ErrorKind::Outside,
                        "obstacle outside the arena",
                        format!(
                            "footprint x in [{:.3}, {:.3}] m, y in [{:.3}, {:.3}] m",
                            lo.x, hi.x, lo.y, hi.y
                        ),
                        box_text(a),
                    );
                }
            }
            kept.push(o);
            paths.push(p);
        }
        rows.push((
            ObstacleRow {
                y_m: y,
                obstacles: kept,
            },
            paths,
        ));
    }
    rows
}

/// Channel `j` runs between row `j - 1` (or the arena floor) and row `j` (or the ceiling), as in
/// the paper's Eq. `nj`; its width at `x` is what the obstacles leave of it.
fn check_channels(
    rep: &mut Reporter<'_>,
    rows: &[(ObstacleRow, Vec<TomlPath>)],
    arena: &Box3,
    need: f64,
) {
    let n = rows.len();
    for j in 0..=n {
        let below = j.checked_sub(1).and_then(|i| rows.get(i));
        let above = rows.get(j);
        let floor = below.map_or(arena.min_m[1], |r| r.0.y_m);
        let ceil = above.map_or(arena.max_m[1], |r| r.0.y_m);
        // Obstacle vertices are added below, so coarser sampling of a huge arena still sees
        // every corner where a polygonal channel is narrowest.
        let span = arena.max_m[0] - arena.min_m[0];
        let step = (span / MAX_CHANNEL_SAMPLES as f64).max(CHANNEL_STEP_M);
        let steps = ((span / step).ceil() as usize).min(MAX_CHANNEL_SAMPLES);
        let mut xs: Vec<f64> = (0..=steps)
            .map(|i| (arena.min_m[0] + i as f64 * step).min(arena.max_m[0]))
            .collect();
        for r in [below, above].into_iter().flatten() {
            for o in &r.0.obstacles {
                xs.extend(o.outline().iter().map(|v| v.x));
                if let Obstacle::Circle { center, .. } = o {
                    xs.push(center.x);
                }
            }
        }
        let mut worst: Option<(f64, f64, Option<TomlPath>)> = None;
        for x in xs {
            let mut bottom = floor;
            let mut culprit = None;
            if let Some(r) = below {
                for (o, p) in r.0.obstacles.iter().zip(&r.1) {
                    if let Some((_, hi)) = o.y_range_at(x) {
                        if hi > bottom {
                            bottom = hi;
                            culprit = Some(p.clone());
                        }
                    }
                }
            }
            let mut top = ceil;
            if let Some(r) = above {
                for (o, p) in r.0.obstacles.iter().zip(&r.1) {
                    if let Some((lo, _)) = o.y_range_at(x) {
                        if lo < top {
                            top = lo;
                            culprit = culprit.or_else(|| Some(p.clone()));
                        }
                    }
                }
            }
            let width = top - bottom;
            if worst.as_ref().is_none_or(|w| width < w.1) {
                worst = Some((x, width, culprit));
            }
        }
        if let Some((x, width, culprit)) = worst {
            if width < need {
                let at = culprit.unwrap_or_else(|| TomlPath::root().key("sole").key("rows"));
                rep.push(
                    &at,
                    ErrorKind::PinchedChannel,
                    format!("obstacle spanning the channel: channel N_{j} (y from {floor} to {ceil} m) pinched at x = {x:.3} m"),
                    format!("{:.3} m left free", width.max(0.0)),
                    format!("at least 2(eta+mu) = {need:.3} m free across the channel"),
                );
            }
        }
    }
}

/// The channel holding `p`, if any (see [`check_channels`]).
fn channel_of(rows: &[ObstacleRow], arena: &Box3, p: Vec2) -> Option<usize> {
    (0..=rows.len()).find(|&j| {
        let floor = j
            .checked_sub(1)
            .and_then(|i| rows.get(i))
            .map_or(arena.min_m[1], |r| r.y_m);
        let ceil = rows.get(j).map_or(arena.max_m[1], |r| r.y_m);
        let below = j.checked_sub(1).and_then(|i| rows.get(i));
        let above = rows.get(j);
        let bottom = below
            .into_iter()
            .flat_map(|r| &r.obstacles)
            .filter_map(|o| o.y_range_at(p.x))
            .map(|r| r.1)
            .fold(floor, f64::max);
        let top = above
            .into_iter()
            .flat_map(|r| &r.obstacles)
            .filter_map(|o| o.y_range_at(p.x))
            .map(|r| r.0)
            .fold(ceil, f64::min);
        // Half-open like the paper's N_j = [Ybar_j, Ybar_{j+1}).
        bottom <= p.y && p.y < top
    })
}

fn event_name(k: RawEventKind) -> &'static str {
    match k {
        RawEventKind::Hover => "hover",
        RawEventKind::Land => "land",
        RawEventKind::RadioSilence => "radio_silence",
        RawEventKind::Crash => "crash",
        RawEventKind::BatteryCritical => "battery_critical",
        RawEventKind::MocapDropout => "mocap_dropout",
    }
}

/// Longest parameter group or name the firmware's TOC carries (`group\0name\0` in one
/// packet, crates/crtp/src/toc.rs `MAX_NAME_BYTES`).
const MAX_PARAM_NAME: usize = 24;

/// Most `[params]` entries (the firmware has a few hundred parameters; a flight tunes a few).
const MAX_PARAMS: usize = 64;

/// The parameters the station itself writes before every flight (flight.rs): `[params]` may
/// replace them only with `override = true`, so a file cannot turn off the Kalman filter or the
/// high-level commander by accident.
fn station_param(name: &str) -> Option<f64> {
    crate::flight::FLIGHT_PARAMS
        .iter()
        .chain(std::iter::once(&crate::flight::FULL_STATE_CONTROLLER))
        .find(|(n, _)| *n == name)
        .map(|(_, v)| *v)
}

/// `[params]`: `group.name` keys (bare or per group), finite values; sorted by name. Returns
/// them and whether the table says `override = true`.
fn params(rep: &mut Reporter<'_>, raw: &BTreeMap<String, RawParam>) -> (Vec<(String, f64)>, bool) {
    let pp = TomlPath::root().key("params");
    let mut out = Vec::new();
    let ok_part = |s: &str| {
        !s.is_empty()
            && s.len() <= MAX_PARAM_NAME
            && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
    };
    let overriding = match raw.get("override") {
        Some(RawParam::Flag(b)) => *b,
        Some(_) => {
            rep.push(
                &pp.key("override"),
                ErrorKind::WrongType,
                "`override` says whether [params] may replace the station's own settings",
                "not a boolean",
                "override = true or override = false",
            );
            false
        }
        None => false,
    };
    let mut replaced: Vec<(String, TomlPath)> = Vec::new();
    let n: usize = raw
        .values()
        .map(|v| match v {
            RawParam::Group(g) => g.len(),
            _ => 1,
        })
        .sum();
    // Each is written to every Crazyflie, one acknowledged packet at a time, before take-off.
    if n > MAX_PARAMS {
        rep.push(
            &pp,
            ErrorKind::OutOfRange,
            "more parameters than a flight sets before take-off",
            format!("{n} entries"),
            format!("at most {MAX_PARAMS}"),
        );
        return (Vec::new(), overriding);
    }
    for (key, v) in raw {
        let entries: Vec<(String, f64, TomlPath)> = match v {
            RawParam::Value(x) if key != "override" => vec![(key.clone(), *x, pp.key(key))],
            RawParam::Group(g) => g
                .iter()
                .map(|(n, x)| (format!("{key}.{n}"), *x, pp.key(key).key(n)))
                .collect(),
            RawParam::Flag(_) if key != "override" => {
                rep.push(
                    &pp.key(key),
                    ErrorKind::WrongType,
                    "wrong type: a parameter value is a number",
                    "a boolean",
                    "a number (true and false are written 1 and 0)",
                );
                continue;
            }
            _ => continue,
        };
        for (name, x, at) in entries {
            let parts: Vec<&str> = name.split('.').collect();
            if parts.len() != 2 || !parts.iter().all(|p| ok_part(p)) {
                rep.push(
                    &at,
                    ErrorKind::OutOfRange,
                    "not a parameter name",
                    format!("\"{name}\""),
                    format!("\"group.name\", letters, digits and `_`, each part 1 to {MAX_PARAM_NAME} characters"),
                );
                continue;
            }
            if let Some(x) = rep.finite(&at, x) {
                if station_param(&name).is_some() {
                    replaced.push((name.clone(), at));
                }
                out.push((name, x));
            }
        }
    }
    if !overriding {
        for (name, at) in replaced {
            let ours = station_param(&name).unwrap_or_default();
            rep.push(
                &at,
                ErrorKind::Combination,
                format!(
                    "replaces the station's own setting {name} = {ours}, which every flight needs"
                ),
                format!("\"{name}\""),
                "no such entry, or `override = true` in [params] to say the file means it",
            );
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    (out, overriding)
}

/// Most agents in one scenario: packed external-pose ids are one byte.
pub(crate) const MAX_AGENTS: usize = 256;
/// Highest packed id a `udp://` agent can have: `sim serve` addresses its Crazyflies
/// E7E7E7E701 to E7E7E7E7FE (crates/sim/src/fleet.rs `FleetConfig::address`).
const MAX_UDP_ID: u8 = 254;

/// Each agent's packed external-pose id, all distinct: radio agents the last byte of their
/// address, UDP agents their position + 1 (what `sim serve --scenario` gives them). A clash
/// would make each of the pair fly on the other's pose, so it is an error at the second one.
fn packed_ids(
    rep: &mut Reporter<'_>,
    agents: &[Agent],
    fleet: &Fleet,
    member_of: &HashMap<&str, (usize, usize)>,
) -> Vec<u8> {
    let mut ids = Vec::with_capacity(agents.len());
    let mut first: HashMap<u8, usize> = HashMap::new();
    for (i, a) in agents.iter().enumerate() {
        let at = member_of
            .get(a.id.as_str())
            .map_or(TomlPath::root().key("teams"), |&(t, m)| {
                TomlPath::root()
                    .key("teams")
                    .index(t)
                    .key("members")
                    .index(m)
            });
        let Some(cf) = fleet.get(&a.id) else { continue };
        let id = match radio_packed_id(&cf.link) {
            Some(id) => id,
            // `sim serve` gives its Crazyflies the low address bytes 1..=254.
            None => match u8::try_from(i + 1).ok().filter(|id| *id <= MAX_UDP_ID) {
                Some(id) => id,
                None => {
                    rep.push(
                        &at,
                        ErrorKind::OutOfRange,
                        format!("no packed external-pose id left for {} (udp:// agents take their position in the scenario + 1, as `sim serve --scenario` addresses them)", a.id),
                        format!("agent {} of {}", i + 1, agents.len()),
                        format!("udp:// agents among the first {MAX_UDP_ID} of the scenario"),
                    );
                    continue;
                }
            },
        };
        if let Some(&j) = first.get(&id) {
            let other = &agents[j].id;
            let uri = |id: &str| fleet.get(id).map_or("", |c| c.link.uri()).to_owned();
            rep.push(
                &at,
                ErrorKind::Duplicate,
                format!(
                    "{other} and {} would share packed external-pose id {id}, so each would fly on the other's position",
                    a.id
                ),
                format!("{} at \"{}\", {other} at \"{}\"", a.id, uri(&a.id), uri(other)),
                "radio addresses whose last bytes differ (udp:// agents take their position in the scenario + 1)",
            );
        } else {
            first.insert(id, i);
        }
        ids.push(id);
    }
    ids
}

/// Validates a scenario whose fleet is already validated.
pub(crate) fn scenario(
    rep: &mut Reporter<'_>,
    raw: &RawScenario,
    file: &str,
    fleet: Fleet,
) -> Option<Scenario> {
    let root = TomlPath::root();
    let before = rep.errors.len();
    let mut duration = rep.positive(&root.key("duration_s"), raw.duration_s, "s");
    if let Some(d) = duration.filter(|d| *d > MAX_DURATION_S) {
        rep.push(
            &root.key("duration_s"),
            ErrorKind::OutOfRange,
            "longer than any Crazyflie battery lasts",
            format!("{d} s"),
            format!("0 < duration_s <= {MAX_DURATION_S} s"),
        );
        duration = None;
    }
    // Checks against the duration are skipped when it is itself wrong.
    let duration_s = duration.unwrap_or(f64::INFINITY);

    // Safety first: its bounds feed most other checks.
    let sp = root.key("safety");
    let s = &raw.safety;
    let eta_m = rep.within(&sp.key("eta_m"), s.eta_m, &ETA).unwrap_or(0.0);
    let mu_m = rep.within(&sp.key("mu_m"), s.mu_m, &MU).unwrap_or(0.0);
    let speed_limit_mps = rep
        .within(&sp.key("speed_limit_mps"), s.speed_limit_mps, &SPEED_LIMIT)
        .unwrap_or(f64::INFINITY);
    let min_separation_m = rep
        .positive(&sp.key("min_separation_m"), s.min_separation_m, "m")
        .unwrap_or(0.0);
    if min_separation_m > 0.0 && mu_m > 0.0 && min_separation_m < 2.0 * mu_m {
        rep.push(
            &sp.key("min_separation_m"),
            ErrorKind::Combination,
            "separation below two agent radii (bodies would touch)",
            fmt_m(min_separation_m),
            format!(">= 2 mu = {} m", 2.0 * mu_m),
        );
    }
    // The plan keeps agents 2(eta + mu) apart; a monitor threshold above that would hold the
    // team on a plan that keeps every bound, from the first tick.
    let bound_m = 2.0 * (eta_m + mu_m);
    if min_separation_m > bound_m + 1e-12 && eta_m > 0.0 && mu_m > 0.0 {
        rep.push(
            &sp.key("min_separation_m"),
            ErrorKind::Combination,
            "separation monitor above the separation the plan keeps: it would hold the team on every flight",
            fmt_m(min_separation_m),
            format!("2 mu <= min_separation_m <= 2(eta + mu) = {bound_m:.3} m"),
        );
    }
    let mocap_stale_s =
        rep.opt_within(&sp.key("mocap_stale_s"), s.mocap_stale_s, 0.1, &MOCAP_STALE);
    let link_loss_s = rep.opt_within(&sp.key("link_loss_s"), s.link_loss_s, 0.5, &LINK_LOSS);
    let tracking_error_limit_m = rep.opt_within(
        &sp.key("tracking_error_limit_m"),
        s.tracking_error_limit_m,
        (3.0 * eta_m).max(0.15),
        &TRACKING_LIMIT,
    );
    if tracking_error_limit_m < eta_m {
        rep.push(
            &sp.key("tracking_error_limit_m"),
            ErrorKind::Combination,
            "failure threshold below the tracking error bound eta",
            fmt_m(tracking_error_limit_m),
            format!(">= eta_m = {eta_m} m"),
        );
    }
    let mocap_rate_min_hz = rep.opt_within(
        &sp.key("mocap_rate_min_hz"),
        s.mocap_rate_min_hz,
        80.0,
        &MOCAP_RATE,
    );
    if mocap_stale_s * mocap_rate_min_hz < 1.0 {
        rep.push(
            &sp.key("mocap_stale_s"),
            ErrorKind::Combination,
            "shorter than one motion-capture frame at the lowest healthy rate: every pose would be stale",
            format!("{mocap_stale_s} s at mocap_rate_min_hz = {mocap_rate_min_hz} Hz"),
            format!(">= 1 / mocap_rate_min_hz = {:.4} s", 1.0 / mocap_rate_min_hz),
        );
    }
    let mocap_rate_max_hz = rep.opt_within(
        &sp.key("mocap_rate_max_hz"),
        s.mocap_rate_max_hz,
        120.0_f64.max(mocap_rate_min_hz),
        &MOCAP_RATE,
    );
    if mocap_rate_max_hz < mocap_rate_min_hz {
        rep.push(
            &sp.key("mocap_rate_max_hz"),
            ErrorKind::Combination,
            "healthy mocap rate band is empty",
            format!("{mocap_rate_max_hz} Hz below mocap_rate_min_hz = {mocap_rate_min_hz} Hz"),
            format!(">= mocap_rate_min_hz = {mocap_rate_min_hz} Hz"),
        );
    }
    let unicast_latency_max_s = rep.opt_within(
        &sp.key("unicast_latency_max_s"),
        s.unicast_latency_max_s,
        0.01,
        &UNICAST_LATENCY,
    );
    let ack_rate_min = rep.opt_within(&sp.key("ack_rate_min"), s.ack_rate_min, 0.9, &ACK_RATE);
    let layer_gamma_per_s = rep.opt_within(
        &sp.key("layer_gamma_per_s"),
        s.layer_gamma_per_s,
        2.0,
        &LAYER_GAMMA,
    );
    let layer_margin_m = rep.opt_within(
        &sp.key("layer_margin_m"),
        s.layer_margin_m,
        eta_m,
        &LAYER_MARGIN,
    );
    let safety = Safety {
        eta_m,
        mu_m,
        speed_limit_mps,
        min_separation_m,
        mocap_stale_s,
        link_loss_s,
        tracking_error_limit_m,
        mocap_rate_min_hz,
        mocap_rate_max_hz,
        ack_rate_min,
        unicast_latency_max_s,
        on_failure: match s.on_failure.unwrap_or(RawOnFailure::Hover) {
            RawOnFailure::Hover => OnFailure::Hover,
            RawOnFailure::Land => OnFailure::Land,
        },
        on_battery_warning: match s.on_battery_warning.unwrap_or(RawOnBatteryWarning::Warn) {
            RawOnBatteryWarning::Warn => OnBatteryWarning::Warn,
            RawOnBatteryWarning::Land => OnBatteryWarning::Land,
        },
        separation_layer: s.separation_layer.unwrap_or(true),
        layer_gamma_per_s,
        layer_margin_m,
        layer_respace: s.layer_respace.unwrap_or(true),
    };
    let sep = safety.separation_bound_m();

    // Arena, geofence, flight.
    let arena = boxed(rep, &root.key("arena"), &raw.arena);
    let geofence = match &raw.geofence {
        Some(g) => boxed(rep, &root.key("geofence"), g),
        None => arena,
    };
    if let (Some(a), Some(g)) = (&arena, &geofence) {
        if !a.contains_box(g) {
            rep.push(
                &root.key("geofence"),
                ErrorKind::Outside,
                "geofence outside the arena",
                box_text(g),
                format!("inside the arena: {}", box_text(a)),
            );
        }
    }
    let fp = root.key("flight");
    let altitude_m = rep
        .positive(&fp.key("altitude_m"), raw.flight.altitude_m, "m")
        .unwrap_or(1.0);
    if altitude_m < MIN_ALTITUDE_M {
        rep.push(
            &fp.key("altitude_m"),
            ErrorKind::OutOfRange,
            "too low to fly: the take-off would end in ground effect, or on the floor",
            fmt_m(altitude_m),
            format!(">= {MIN_ALTITUDE_M} m, inside the geofence"),
        );
    }
    if let Some(g) = &geofence {
        if !(g.min_m[2] < altitude_m && altitude_m < g.max_m[2]) {
            rep.push(
                &fp.key("altitude_m"),
                ErrorKind::Outside,
                "altitude outside the geofence",
                fmt_m(altitude_m),
                format!("{} < altitude_m < {} m", g.min_m[2], g.max_m[2]),
            );
        }
    }
    // Take-off and landing climb at altitude / duration on average: no faster than the
    // speed limit (the firmware's smooth trajectory peaks at about twice the average).
    let climb = |rep: &mut Reporter<'_>, key: &str, v: Option<f64>| -> f64 {
        let d = rep.opt_within(&fp.key(key), v, 2.5, &TAKEOFF);
        let rate = altitude_m / d;
        if rate > speed_limit_mps {
            rep.push(
                &fp.key(key),
                ErrorKind::Combination,
                "climbs faster than the safety speed limit",
                format!("{d:?} s for altitude_m = {altitude_m:?} m: {rate:.3} m/s"),
                format!(
                    ">= altitude_m / safety.speed_limit_mps = {:.3} s",
                    altitude_m / speed_limit_mps
                ),
            );
        }
        d
    };
    let takeoff_duration_s = climb(rep, "takeoff_duration_s", raw.flight.takeoff_duration_s);
    let landing_duration_s = climb(rep, "landing_duration_s", raw.flight.landing_duration_s);
    let flight = Flight {
        altitude_m,
        takeoff_duration_s,
        landing_duration_s,
        goal_tolerance_m: rep.opt_within(
            &fp.key("goal_tolerance_m"),
            raw.flight.goal_tolerance_m,
            0.1,
            &GOAL_TOLERANCE,
        ),
        missing_allowed: raw.flight.missing_allowed.unwrap_or(0),
        start_tolerance_m: rep.opt_within(
            &fp.key("start_tolerance_m"),
            raw.flight.start_tolerance_m,
            0.15,
            &START_TOLERANCE,
        ),
    };

    // Mode sections: exactly the selected one.
    let sections: [(&str, bool, RawMode); 4] = [
        ("sncf", raw.sncf.is_some(), RawMode::Sncf),
        ("tvnc", raw.tvnc.is_some(), RawMode::Tvnc),
        ("tvc", raw.tvc.is_some(), RawMode::Tvc),
        ("sole", raw.sole.is_some(), RawMode::Sole),
    ];
    let mode_name = sections
        .iter()
        .find(|s| s.2 == raw.mode)
        .map_or("?", |s| s.0);
    for (name, present, m) in sections {
        if present && m != raw.mode {
            rep.push(
                &root.key(name),
                ErrorKind::Combination,
                format!("[{name}] parameters given but mode is `{mode_name}`"),
                format!("[{name}]"),
                format!("only [{mode_name}] (remove [{name}] or set mode = \"{name}\")"),
            );
        } else if !present && m == raw.mode {
            rep.push(
                &root.key("mode"),
                ErrorKind::MissingKey,
                format!("mode `{name}` needs its [{name}] section"),
                "nothing".to_owned(),
                format!("a [{name}] table (see docs/scenarios.md)"),
            );
        }
    }
    let check_speed = |rep: &mut Reporter<'_>, p: &TomlPath, v: f64| -> f64 {
        let v = rep.positive(p, v, "m/s").unwrap_or(0.0);
        if v > 0.0 && v < MIN_SPEED_MPS {
            rep.push(
                p,
                ErrorKind::OutOfRange,
                "too slow to get anywhere: 1 cm/s crosses a lab arena in minutes",
                format!("{v} m/s"),
                format!("{MIN_SPEED_MPS} <= value <= safety.speed_limit_mps m/s"),
            );
        }
        if v > speed_limit_mps {
            rep.push(
                p,
                ErrorKind::Combination,
                "faster than the safety speed limit",
                format!("{v} m/s"),
                format!("<= safety.speed_limit_mps = {speed_limit_mps} m/s"),
            );
        }
        v
    };
    let check_delta = |rep: &mut Reporter<'_>, p: &TomlPath, v: f64| -> f64 {
        let v = rep.positive(p, v, "m").unwrap_or(0.0);
        if v > EXCLUSION_MAX_M {
            rep.push(
                p,
                ErrorKind::OutOfRange,
                "exclusion radius larger than a lab arena allows",
                fmt_m(v),
                format!("2(eta+mu) <= value <= {EXCLUSION_MAX_M} m"),
            );
        }
        if v > 0.0 && v < sep {
            rep.push(
                p,
                ErrorKind::Combination,
                "exclusion radius below the separation bound",
                fmt_m(v),
                format!(">= 2(eta+mu) = {sep:.3} m"),
            );
        }
        v
    };
    let mut sole_rows: Vec<(ObstacleRow, Vec<TomlPath>)> = Vec::new();
    let mode = match raw.mode {
        RawMode::Sncf => raw.sncf.map(|m| {
            let p = root.key("sncf");
            let heading = rep
                .within(&p.key("heading_deg"), m.heading_deg, &HEADING)
                .unwrap_or(0.0);
            Mode::Sncf(Sncf {
                speed_mps: check_speed(rep, &p.key("speed_mps"), m.speed_mps),
                heading_rad: heading.to_radians(),
                exclusion_radius_m: check_delta(
                    rep,
                    &p.key("exclusion_radius_m"),
                    m.exclusion_radius_m,
                ),
            })
        }),
        RawMode::Tvnc => raw.tvnc.map(|m| {
            let p = root.key("tvnc");
            Mode::Tvnc(Tvnc {
                speed_mps: check_speed(rep, &p.key("speed_mps"), m.speed_mps),
                exclusion_radius_m: check_delta(
                    rep,
                    &p.key("exclusion_radius_m"),
                    m.exclusion_radius_m,
                ),
            })
        }),
        RawMode::Tvc => raw.tvc.map(|m| {
            let p = root.key("tvc");
            let speed_mps = check_speed(rep, &p.key("speed_mps"), m.speed_mps);
            let n_tau = rep.count_within(
                &p.key("n_tau"),
                m.n_tau,
                1,
                MAX_N_TAU,
                "look-ahead steps: each is a prediction of every other team's agents",
            );
            let dt_s = rep.within(&p.key("dt_s"), m.dt_s, &DT).unwrap_or(0.0);
            // Another team is seen only inside the look-ahead box: shorter than the separation
            // bound, it is seen when it is already too close.
            let ahead = speed_mps * f64::from(n_tau) * dt_s;
            if ahead > 0.0 && ahead < sep {
                rep.push(
                    &p.key("dt_s"),
                    ErrorKind::Combination,
                    "look-ahead shorter than the separation bound: other teams would be seen too late",
                    format!("speed_mps * n_tau * dt_s = {ahead:.3} m"),
                    format!(">= 2(eta+mu) = {sep:.3} m"),
                );
            }
            Mode::Tvc(Tvc {
                speed_mps,
                exclusion_radius_m: check_delta(
                    rep,
                    &p.key("exclusion_radius_m"),
                    m.exclusion_radius_m,
                ),
                delta_m: rep.within(&p.key("delta_m"), m.delta_m, &DELTA).unwrap_or(0.0),
                n_tau,
                dt_s,
            })
        }),
        RawMode::Sole => raw.sole.as_ref().map(|m| {
            let p = root.key("sole");
            sole_rows = obstacles(rep, m, arena.as_ref());
            if let Some(a) = &arena {
                check_channels(rep, &sole_rows, a, sep);
            }
            Mode::Sole(Sole {
                speed_mps: check_speed(rep, &p.key("speed_mps"), m.speed_mps),
                nodes_along: rep.count_within(
                    &p.key("nodes_along"),
                    m.nodes_along,
                    3,
                    MAX_NODES_ALONG,
                    "grid nodes along each channel: the mesh is solved before every flight",
                ),
                nodes_across: rep.count_within(
                    &p.key("nodes_across"),
                    m.nodes_across,
                    3,
                    MAX_NODES_ACROSS,
                    "grid nodes across each channel: the mesh is solved before every flight",
                ),
                rows: sole_rows.iter().map(|r| r.0.clone()).collect(),
            })
        }),
    };

    // Planner.
    let planner_kind = raw.planner.unwrap_or(RawPlanner::Flow);
    let planner = match (planner_kind, raw.orca) {
        (RawPlanner::Flow, None) => Some(Planner::Flow),
        (RawPlanner::Flow, Some(_)) => {
            rep.push(
                &root.key("orca"),
                ErrorKind::Combination,
                "[orca] parameters given but planner is `flow`",
                "[orca]",
                "planner = \"orca\", or no [orca] table",
            );
            None
        }
        (RawPlanner::Orca, None) => {
            rep.push(
                &root.key("planner"),
                ErrorKind::MissingKey,
                "planner `orca` needs its [orca] section",
                "nothing",
                "an [orca] table (see docs/scenarios.md)",
            );
            None
        }
        (RawPlanner::Orca, Some(o)) => {
            let p = root.key("orca");
            Some(Planner::Orca(Orca {
                speed_mps: check_speed(rep, &p.key("speed_mps"), o.speed_mps),
                time_horizon_s: rep
                    .within(&p.key("time_horizon_s"), o.time_horizon_s, &TIME_HORIZON)
                    .unwrap_or(0.0),
                neighbor_distance_m: rep
                    .within(
                        &p.key("neighbor_distance_m"),
                        o.neighbor_distance_m,
                        &NEIGHBOR_DISTANCE,
                    )
                    .unwrap_or(0.0),
                max_neighbors: rep.count_within(
                    &p.key("max_neighbors"),
                    o.max_neighbors,
                    1,
                    MAX_AGENTS as u32,
                    "neighbours: at most every other agent",
                ),
            }))
        }
    };

    // Teams and agents.
    let mut teams = Vec::new();
    let mut agents: Vec<Agent> = Vec::new();
    let mut starts: Vec<Placed> = Vec::new();
    let mut goals: Vec<Placed> = Vec::new();
    let mut member_of: HashMap<&str, (usize, usize)> = HashMap::new();
    let mut team_names: HashMap<&str, usize> = HashMap::new();
    if raw.teams.is_empty() {
        rep.push(
            &root.key("teams"),
            ErrorKind::MissingKey,
            "no teams",
            "nothing",
            "at least one [[teams]] entry",
        );
    }
    // Every pose broadcast reaches every Crazyflie, which picks its own by a one-byte id:
    // more agents than ids cannot fly, and the pairwise checks below must stay cheap.
    let members: usize = raw.teams.iter().map(|t| t.members.len()).sum();
    if members > MAX_AGENTS {
        rep.push(
            &root.key("teams"),
            ErrorKind::OutOfRange,
            "more Crazyflies than packed external-pose ids: each is told its pose by a one-byte id (the last byte of its radio address) in broadcasts every Crazyflie hears",
            format!("{members} team members"),
            format!("at most {MAX_AGENTS} Crazyflies in one scenario"),
        );
        return None;
    }
    for (t, team) in raw.teams.iter().enumerate() {
        let tp = root.key("teams").index(t);
        if let Some(first) = team_names.insert(&team.name, t) {
            rep.push(
                &tp.key("name"),
                ErrorKind::Duplicate,
                "team name used twice",
                format!("\"{}\"", team.name),
                format!("a unique name (already teams[{first}])"),
            );
        }
        let role = match team.role.unwrap_or(RawRole::Cooperative) {
            RawRole::Cooperative => Role::Cooperative,
            RawRole::Noncooperative => Role::Noncooperative,
        };
        if team.members.is_empty() {
            rep.push(
                &tp.key("members"),
                ErrorKind::OutOfRange,
                "empty team",
                "[]",
                "at least one Crazyflie id",
            );
        }
        let n = team.members.len();
        if let Some(s) = &team.starts_m {
            if s.len() != n {
                rep.push(
                    &tp.key("starts_m"),
                    ErrorKind::OutOfRange,
                    "one start per member",
                    format!("{} starts for {n} members", s.len()),
                    format!("{n} [x, y] pairs, or no starts_m (fleet positions)"),
                );
            }
        }
        match (role, &team.goals_m) {
            (Role::Cooperative, None) => rep.push(
                &tp,
                ErrorKind::MissingKey,
                "cooperative team without goals",
                "no goals_m",
                format!("goals_m with {n} [x, y] pairs"),
            ),
            (Role::Cooperative, Some(g)) if g.len() != n => rep.push(
                &tp.key("goals_m"),
                ErrorKind::OutOfRange,
                "one goal per member",
                format!("{} goals for {n} members", g.len()),
                format!("{n} [x, y] pairs"),
            ),
            (Role::Noncooperative, Some(_)) => rep.push(
                &tp.key("goals_m"),
                ErrorKind::Combination,
                "non-cooperative teams fly their timeline path, not goals",
                "goals_m",
                "no goals_m; one [[timeline.paths]] per member",
            ),
            _ => {}
        }
        let mut members = Vec::new();
        for (m, id) in team.members.iter().enumerate() {
            let mp = tp.key("members").index(m);
            if let Some(&(ft, fm)) = member_of.get(id.as_str()) {
                rep.push(
                    &mp,
                    ErrorKind::Duplicate,
                    "Crazyflie in two teams",
                    format!("\"{id}\""),
                    format!("each Crazyflie in one team (already teams[{ft}].members[{fm}])"),
                );
                continue;
            }
            let Some(cf) = fleet.get(id) else {
                let known: Vec<&str> = fleet
                    .crazyflies()
                    .iter()
                    .filter(|c| c.enabled)
                    .map(|c| c.id.as_str())
                    .collect();
                rep.push(
                    &mp,
                    ErrorKind::UnknownName,
                    format!("unknown Crazyflie (not in {})", fleet.file()),
                    format!("\"{id}\""),
                    format!("one of: {}", known.join(", ")),
                );
                continue;
            };
            if !cf.enabled {
                rep.push(
                    &mp,
                    ErrorKind::Combination,
                    format!("Crazyflie disabled in {}", fleet.file()),
                    format!("\"{id}\""),
                    "an enabled Crazyflie (enabled = true in the fleet)",
                );
                continue;
            }
            member_of.insert(id, (t, m));
            let (start, start_at) = match team.starts_m.as_ref().and_then(|s| s.get(m)) {
                Some(s) => {
                    let at = tp.key("starts_m").index(m);
                    (rep.xy(&at, s.0), at)
                }
                None => (
                    Some(Vec2::new(
                        cf.initial_position_m[0],
                        cf.initial_position_m[1],
                    )),
                    mp.clone(),
                ),
            };
            let goal = match (role, team.goals_m.as_ref().and_then(|g| g.get(m))) {
                (Role::Cooperative, Some(g)) => {
                    let at = tp.key("goals_m").index(m);
                    rep.xy(&at, g.0).map(|g| (g, at))
                }
                _ => None,
            };
            let Some(start) = start else { continue };
            starts.push(Placed {
                at: start_at,
                p: start,
                what: "start",
            });
            // `goals` lists, in agent order, exactly the agents whose goal is Some.
            let goal = goal.map(|(g, at)| {
                goals.push(Placed {
                    at,
                    p: g,
                    what: "goal",
                });
                g
            });
            members.push(agents.len());
            agents.push(Agent {
                id: id.clone(),
                team: t,
                role,
                start,
                goal,
            });
        }
        teams.push(Team {
            name: team.name.clone(),
            role,
            members,
        });
    }

    let packed_ids = packed_ids(rep, &agents, &fleet, &member_of);

    // Positions: inside the geofence, apart, clear of obstacles.
    if let Some(g) = &geofence {
        for pl in starts.iter().chain(&goals) {
            if !g.contains_xy(pl.p) {
                let within = if arena.as_ref().is_some_and(|a| !a.contains_xy(pl.p)) {
                    "arena"
                } else {
                    "geofence"
                };
                rep.push(
                    &pl.at,
                    ErrorKind::Outside,
                    format!("{} outside the {within}", pl.what),
                    fmt_xy(pl.p),
                    format!("inside the geofence: {}", box_text(g)),
                );
            }
        }
    }
    // With the separation layer on, starts and goals must leave it its margin: it keeps the
    // references that far apart, so closer starts begin infeasible and closer goals cannot
    // both be reached.
    let (apart, apart_what) = if safety.separation_layer {
        (
            sep + 2.0 * safety.layer_margin_m,
            "2(eta+mu) + 2 layer_margin_m",
        )
    } else {
        (sep, "2(eta+mu)")
    };
    for set in [&starts, &goals] {
        for (i, a) in set.iter().enumerate() {
            for b in set.iter().take(i) {
                let d = a.p.distance(b.p);
                if d < apart {
                    rep.push(
                        &a.at,
                        ErrorKind::Overlap,
                        format!(
                            "{}s too close: {:.3} m from {} at {}",
                            a.what,
                            d,
                            b.at,
                            fmt_xy(b.p)
                        ),
                        fmt_xy(a.p),
                        format!(
                            "at least {apart_what} = {apart:.3} m from every other {}",
                            a.what
                        ),
                    );
                }
            }
        }
    }
    for (row, paths) in &sole_rows {
        for (o, op) in row.obstacles.iter().zip(paths) {
            for pl in starts.iter().chain(&goals) {
                let d = o.distance(pl.p);
                if d < eta_m + mu_m {
                    rep.push(
                        &pl.at,
                        ErrorKind::Outside,
                        format!("{} inside obstacle {op} (inflated by eta+mu)", pl.what),
                        fmt_xy(pl.p),
                        format!(
                            "at least eta+mu = {:.3} m from every obstacle",
                            eta_m + mu_m
                        ),
                    );
                }
            }
        }
    }

    // Mode and team combinations, reachability.
    let coop = teams.iter().filter(|t| t.role == Role::Cooperative).count();
    let noncoop = teams.len() - coop;
    let tp = root.key("teams");
    let (need_coop, need_noncoop): (&str, &str) = match raw.mode {
        RawMode::Sncf | RawMode::Sole => ("exactly 1", "0"),
        RawMode::Tvnc => ("exactly 1", "at least 1"),
        RawMode::Tvc => ("at least 2", "0"),
    };
    let ok = match raw.mode {
        RawMode::Sncf | RawMode::Sole => coop == 1 && noncoop == 0,
        RawMode::Tvnc => coop == 1 && noncoop >= 1,
        RawMode::Tvc => coop >= 2 && noncoop == 0,
    };
    if !ok && !teams.is_empty() {
        rep.push(
            &tp,
            ErrorKind::Combination,
            format!("teams do not fit mode `{mode_name}`"),
            format!("{coop} cooperative and {noncoop} non-cooperative teams"),
            format!("{need_coop} cooperative and {need_noncoop} non-cooperative for `{mode_name}`"),
        );
    }
    if let Some(Mode::Sncf(m)) = &mode {
        let dir = Vec2::new(m.heading_rad.cos(), m.heading_rad.sin());
        for (a, pl) in agents.iter().filter(|a| a.goal.is_some()).zip(goals.iter()) {
            if let Some(g) = a.goal {
                let ahead = (g.x - a.start.x) * dir.x + (g.y - a.start.y) * dir.y;
                if ahead <= 0.0 {
                    rep.push(
                        &pl.at,
                        ErrorKind::Unreachable,
                        format!(
                            "goal not downstream of {}'s start along the constant SNCF heading",
                            a.id
                        ),
                        format!("{} from start {}", fmt_xy(g), fmt_xy(a.start)),
                        "a goal ahead of the start along sncf.heading_deg",
                    );
                }
            }
        }
    }
    if let (Some(Mode::Sole(s)), Some(a)) = (&mode, &arena) {
        for (ag, pl) in agents.iter().filter(|a| a.goal.is_some()).zip(goals.iter()) {
            let Some(g) = ag.goal else { continue };
            let (cs, cg) = (channel_of(&s.rows, a, ag.start), channel_of(&s.rows, a, g));
            if cs != cg || g.x <= ag.start.x {
                let ch = |c: Option<usize>| c.map_or("none".to_owned(), |c| format!("N_{c}"));
                rep.push(
                    &pl.at,
                    ErrorKind::Unreachable,
                    format!(
                        "SOLE agents keep their channel and fly along +x: {} starts in channel {}",
                        ag.id,
                        ch(cs)
                    ),
                    format!("goal {} in channel {}", fmt_xy(g), ch(cg)),
                    format!("a goal in channel {} with x > {} m", ch(cs), ag.start.x),
                );
            }
        }
    }

    // Timeline.
    let index_of: HashMap<&str, usize> = agents
        .iter()
        .enumerate()
        .map(|(i, a)| (a.id.as_str(), i))
        .collect();
    let mut events = Vec::new();
    let mut failed: HashMap<usize, (f64, usize)> = HashMap::new();
    let ep = root.key("timeline").key("events");
    for (e, ev) in raw.timeline.events.iter().enumerate() {
        let p = ep.index(e);
        let t = rep.non_negative(&p.key("t_s"), ev.t_s, "s");
        if let Some(t) = t {
            if t > duration_s {
                rep.push(
                    &p.key("t_s"),
                    ErrorKind::OutOfRange,
                    "event after the end of the mission",
                    format!("{t} s"),
                    format!("0 <= t_s <= duration_s = {duration_s} s"),
                );
            }
        }
        let Some(&agent) = index_of.get(ev.agent.as_str()) else {
            let ids: Vec<&str> = agents.iter().map(|a| a.id.as_str()).collect();
            rep.push(
                &p.key("agent"),
                ErrorKind::UnknownName,
                "event for an agent not flying in this scenario",
                format!("\"{}\"", ev.agent),
                format!("a team member: {}", ids.join(", ")),
            );
            continue;
        };
        if raw.mode == RawMode::Sole {
            rep.push(&p, ErrorKind::Combination, "scripted failures need an analytic mode: the SOLE grid cannot wrap a new singular agent", format!("kind = \"{}\" in mode `sole`", event_name(ev.kind)), "no [[timeline.events]] in sole; use sncf, tvnc or tvc");
            continue;
        }
        if let Some(&(t0, e0)) = failed.get(&agent) {
            rep.push(
                &p.key("agent"),
                ErrorKind::Duplicate,
                format!("agent already fails at t = {t0} s (timeline.events[{e0}])"),
                format!("\"{}\"", ev.agent),
                "one failure per agent",
            );
            continue;
        }
        let Some(t) = t else { continue };
        failed.insert(agent, (t, e));
        let kind = match ev.kind {
            RawEventKind::Hover => FailureKind::Hover,
            RawEventKind::Land => FailureKind::Land,
            RawEventKind::RadioSilence => FailureKind::RadioSilence,
            RawEventKind::Crash => FailureKind::Crash,
            RawEventKind::BatteryCritical => FailureKind::BatteryCritical,
            RawEventKind::MocapDropout => FailureKind::MocapDropout,
        };
        let duration_s = match (ev.duration_s, kind) {
            (None, _) => None,
            (Some(d), FailureKind::MocapDropout) => {
                let d = rep.positive(&p.key("duration_s"), d, "s");
                if let Some(d) = d.filter(|d| *d > duration_s) {
                    rep.push(
                        &p.key("duration_s"),
                        ErrorKind::OutOfRange,
                        "dropout longer than the mission",
                        format!("{d} s"),
                        format!(
                            "0 < duration_s <= the mission's {duration_s} s (or none: to the end)"
                        ),
                    );
                }
                d
            }
            (Some(d), _) => {
                rep.push(
                    &p.key("duration_s"),
                    ErrorKind::Combination,
                    "only a mocap dropout lasts a given time",
                    format!("duration_s = {d} with kind = \"{}\"", event_name(ev.kind)),
                    "duration_s with kind = \"mocap_dropout\" only",
                );
                None
            }
        };
        events.push(Event {
            t_s: t,
            agent,
            kind,
            duration_s,
        });
    }
    if raw.mode == RawMode::Sncf {
        let coop_agents = agents
            .iter()
            .filter(|a| a.role == Role::Cooperative)
            .count();
        if coop_agents > 0 && failed.len() >= coop_agents {
            rep.push(
                &ep,
                ErrorKind::Combination,
                "every agent fails: nobody is left to plan for",
                format!("{} failures for {coop_agents} agents", failed.len()),
                "fewer failures than agents",
            );
        }
    }
    events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));

    let mut paths = Vec::new();
    let mut has_path: HashSet<usize> = HashSet::new();
    let pp = root.key("timeline").key("paths");
    for (k, path) in raw.timeline.paths.iter().enumerate() {
        let p = pp.index(k);
        let Some(&agent) = index_of.get(path.agent.as_str()) else {
            rep.push(
                &p.key("agent"),
                ErrorKind::UnknownName,
                "path for an agent not flying in this scenario",
                format!("\"{}\"", path.agent),
                "a member of a non-cooperative team",
            );
            continue;
        };
        if agents
            .get(agent)
            .is_some_and(|a| a.role != Role::Noncooperative)
        {
            rep.push(
                &p.key("agent"),
                ErrorKind::Combination,
                "path for a cooperative agent (the planner steers it)",
                format!("\"{}\"", path.agent),
                "a member of a non-cooperative team",
            );
            continue;
        }
        if !has_path.insert(agent) {
            rep.push(
                &p.key("agent"),
                ErrorKind::Duplicate,
                "second path for the same agent",
                format!("\"{}\"", path.agent),
                "one path per non-cooperative agent",
            );
            continue;
        }
        let speed = rep
            .positive(&p.key("speed_mps"), path.speed_mps, "m/s")
            .unwrap_or(0.0);
        if speed > 0.0 && speed < MIN_SPEED_MPS {
            rep.push(
                &p.key("speed_mps"),
                ErrorKind::OutOfRange,
                "too slow to get anywhere: 1 cm/s crosses a lab arena in minutes",
                format!("{speed} m/s"),
                format!("{MIN_SPEED_MPS} <= value <= safety.speed_limit_mps m/s"),
            );
        }
        if speed > speed_limit_mps {
            rep.push(
                &p.key("speed_mps"),
                ErrorKind::Combination,
                "faster than the safety speed limit",
                format!("{speed} m/s"),
                format!("<= safety.speed_limit_mps = {speed_limit_mps} m/s"),
            );
        }
        let start_s = match path.start_s {
            Some(v) => rep.non_negative(&p.key("start_s"), v, "s").unwrap_or(0.0),
            None => 0.0,
        };
        if start_s > duration_s {
            rep.push(
                &p.key("start_s"),
                ErrorKind::OutOfRange,
                "path starts after the end of the mission",
                format!("{start_s} s"),
                format!("<= duration_s = {duration_s} s"),
            );
        }
        if path.waypoints_m.len() > MAX_WAYPOINTS {
            rep.push(
                &p.key("waypoints_m"),
                ErrorKind::OutOfRange,
                "too many waypoints",
                format!("{} waypoints", path.waypoints_m.len()),
                format!("1 to {MAX_WAYPOINTS} [x, y] waypoints"),
            );
            continue;
        }
        if path.waypoints_m.is_empty() {
            rep.push(
                &p.key("waypoints_m"),
                ErrorKind::OutOfRange,
                "no waypoints",
                "[]",
                "at least one [x, y] waypoint",
            );
        }
        let mut wps = Vec::new();
        for (w, wp) in path.waypoints_m.iter().enumerate() {
            let at = p.key("waypoints_m").index(w);
            let Some(v) = rep.xy(&at, wp.0) else { continue };
            if let Some(g) = &geofence {
                if !g.contains_xy(v) {
                    rep.push(
                        &at,
                        ErrorKind::Outside,
                        "waypoint outside the geofence",
                        fmt_xy(v),
                        format!("inside the geofence: {}", box_text(g)),
                    );
                }
            }
            wps.push(v);
        }
        let from = agents.get(agent).map_or(Vec2::new(0.0, 0.0), |a| a.start);
        paths.push(Path {
            agent,
            from,
            speed_mps: speed,
            start_s,
            waypoints: wps,
        });
    }
    for (i, a) in agents.iter().enumerate() {
        if a.role == Role::Noncooperative && !has_path.contains(&i) {
            let at = raw
                .teams
                .get(a.team)
                .and_then(|t| t.members.iter().position(|m| *m == a.id))
                .map_or(tp.index(a.team), |m| {
                    tp.index(a.team).key("members").index(m)
                });
            rep.push(
                &at,
                ErrorKind::MissingKey,
                "non-cooperative agent without a path",
                format!("\"{}\"", a.id),
                "a [[timeline.paths]] entry with agent = this id",
            );
        }
    }

    // Radio.
    let rp = root.key("radio");
    let r = &raw.radio;
    let setpoint_rate_hz = rep.opt_within(
        &rp.key("setpoint_rate_hz"),
        r.setpoint_rate_hz,
        100.0,
        &SETPOINT_RATE,
    );
    let external_pose_rate_hz = rep.opt_within(
        &rp.key("external_pose_rate_hz"),
        r.external_pose_rate_hz,
        100.0,
        &POSE_RATE,
    );
    let poll_rate_hz = rep.opt_within(&rp.key("poll_rate_hz"), r.poll_rate_hz, 0.0, &POLL_RATE);
    let pose_repeats = rep.count_within(
        &rp.key("pose_repeats"),
        r.pose_repeats.unwrap_or(1),
        1,
        MAX_POSE_REPEATS,
        "copies of each pose broadcast: each costs air time at the pose rate",
    );
    // Crazyswarm2 repeats broadcast commands 15 times, 1 ms apart (crazyswarm2:
    // crazyflie/config/crazyflies.yaml `broadcasts.num_repeats`).
    let command_repeats = rep.count_within(
        &rp.key("command_repeats"),
        r.command_repeats.unwrap_or(15),
        1,
        MAX_COMMAND_REPEATS,
        "copies of each broadcast command, 1 ms apart: more would delay a stop",
    );
    let setpoint = match r.setpoint.unwrap_or(RawSetpoint::FullState) {
        RawSetpoint::Position => SetpointKind::Position,
        RawSetpoint::FullState => SetpointKind::FullState,
    };
    let external_pose = match r.external_pose.unwrap_or(RawExternalPose::Position) {
        RawExternalPose::Position => ExternalPose::Position,
        RawExternalPose::Pose => ExternalPose::Pose,
    };
    let mut dongles: Vec<(Dongle, TomlPath)> = Vec::new();
    for (d, dg) in r.dongles.iter().enumerate() {
        let p = rp.key("dongles").index(d);
        if dongles.iter().any(|(x, _)| x.dongle == dg.dongle) {
            rep.push(
                &p.key("dongle"),
                ErrorKind::Duplicate,
                "dongle listed twice",
                format!("\"{}\"", dg.dongle),
                "each dongle once",
            );
            continue;
        }
        let kind = match dg.kind {
            RawDongleKind::CrazyradioPa => DongleKind::CrazyradioPa,
            RawDongleKind::Crazyradio2 => DongleKind::Crazyradio2,
        };
        let inline_mode = dg.inline_mode.unwrap_or(false);
        if inline_mode && kind != DongleKind::Crazyradio2 {
            rep.push(
                &p.key("inline_mode"),
                ErrorKind::Combination,
                "inline mode exists only on the Crazyradio 2.0",
                "inline_mode = true on a crazyradio_pa",
                "inline_mode = false, or kind = \"crazyradio2\"",
            );
        }
        let capacity_pps = match dg.capacity_pps {
            Some(c) => rep
                .within(&p.key("capacity_pps"), c, &CAPACITY)
                // With the error recorded, the default keeps the budget check from piling a
                // second, derived error on the first.
                .unwrap_or_else(|| budget::default_capacity_pps(kind, inline_mode)),
            None => budget::default_capacity_pps(kind, inline_mode),
        };
        dongles.push((
            Dongle {
                dongle: dg.dongle.clone(),
                kind,
                inline_mode,
                capacity_pps,
            },
            p,
        ));
    }
    let mut per_dongle: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    let mut dongle_channels: BTreeMap<&str, BTreeSet<(u8, DataRate)>> = BTreeMap::new();
    for a in &agents {
        if let Some(Crazyflie {
            link: link @ Link::Radio { dongle, .. },
            ..
        }) = fleet.get(&a.id)
        {
            per_dongle
                .entry(dongle.as_str())
                .or_default()
                .push(a.id.as_str());
            if let Ok(LinkUri::Radio(r)) = link.uri().parse::<LinkUri>() {
                dongle_channels
                    .entry(dongle.as_str())
                    .or_default()
                    .insert((r.channel(), r.rate()));
            }
        }
    }
    let explicit = !dongles.is_empty();
    for (d, ids) in &per_dongle {
        if !dongles.iter().any(|(x, _)| x.dongle == *d) {
            if explicit {
                let listed: Vec<String> = dongles
                    .iter()
                    .map(|(x, _)| format!("\"{}\"", x.dongle))
                    .collect();
                rep.push(
                    &rp.key("dongles"),
                    ErrorKind::UnknownName,
                    format!("dongle used by {} not listed", ids.join(", ")),
                    format!("\"{d}\""),
                    format!(
                        "one of the listed dongles: {}, or list it",
                        listed.join(", ")
                    ),
                );
            } else {
                let kind = DongleKind::CrazyradioPa;
                dongles.push((
                    Dongle {
                        dongle: (*d).to_owned(),
                        kind,
                        inline_mode: false,
                        capacity_pps: budget::default_capacity_pps(kind, false),
                    },
                    rp.clone(),
                ));
            }
        }
    }
    let rates = Rates {
        setpoint_rate_hz,
        poll_rate_hz,
        external_pose_rate_hz,
        pose_repeats,
        external_pose,
        broadcast_agents: agents.len(),
    };
    let mut budgets = Vec::new();
    for (d, at) in &dongles {
        let n = per_dongle.get(d.dongle.as_str()).map_or(0, Vec::len);
        let channels = dongle_channels
            .get(d.dongle.as_str())
            .map_or(1, BTreeSet::len);
        let b = budget::estimate(d, n, channels, &rates);
        if b.needed_pps > b.capacity_pps {
            rep.push(
                at,
                ErrorKind::RadioBudget,
                format!("dongle \"{}\" over budget for {} Crazyflies ({} setpoints, {} polls, {} broadcast, {} address switches per second)", d.dongle, n, b.setpoint_pps, b.poll_pps, b.broadcast_pps, b.switch_pps),
                format!("{} transfers/s needed", b.needed_pps),
                format!("at most {} transfers/s: spread the Crazyflies over more dongles, lower setpoint_rate_hz, or use Crazyradio 2.0 inline mode", b.capacity_pps),
            );
        }
        budgets.push(b);
    }
    let radio = Radio {
        setpoint,
        setpoint_rate_hz,
        external_pose,
        external_pose_rate_hz,
        pose_repeats,
        command_repeats,
        poll_rate_hz,
        dongles: dongles.into_iter().map(|(d, _)| d).collect(),
        budget: budgets,
    };

    // Simulation.
    let smp = root.key("simulation");
    let sm = &raw.simulation;
    let ratio = |rep: &mut Reporter<'_>, k: &str, v: Option<f64>| {
        rep.opt_within(&smp.key(k), v, 0.0, &LOSS_RATIO)
    };
    let simulation = Simulation {
        seed: sm.seed.unwrap_or(0),
        packet_loss_ratio: ratio(rep, "packet_loss_ratio", sm.packet_loss_ratio),
        ack_loss_ratio: ratio(rep, "ack_loss_ratio", sm.ack_loss_ratio),
        mocap_dropout_ratio: ratio(rep, "mocap_dropout_ratio", sm.mocap_dropout_ratio),
        mocap_noise_m: rep.opt_within(
            &smp.key("mocap_noise_m"),
            sm.mocap_noise_m,
            0.0,
            &MOCAP_NOISE,
        ),
        mocap_latency_s: rep.opt_within(
            &smp.key("mocap_latency_s"),
            sm.mocap_latency_s,
            0.0,
            &MOCAP_LATENCY,
        ),
        mocap_rate_hz: rep.opt_within(
            &smp.key("mocap_rate_hz"),
            sm.mocap_rate_hz,
            100.0,
            &SIM_MOCAP_RATE,
        ),
    };

    let (params, params_override) = params(rep, &raw.params);
    let n_agents = agents.len();
    if n_agents > 0 && flight.missing_allowed as usize >= n_agents {
        rep.push(
            &root.key("flight").key("missing_allowed"),
            ErrorKind::OutOfRange,
            "nobody would be left to fly",
            format!("{} of {n_agents} Crazyflies", flight.missing_allowed),
            format!("at most {}", n_agents - 1),
        );
    }
    let mocap = raw
        .mocap
        .as_ref()
        .and_then(|m| mocap(rep, &root.key("mocap"), m));

    if rep.errors.len() != before {
        return None;
    }
    let name = raw.name.clone().unwrap_or_else(|| {
        let base = file.rsplit(['/', '\\']).next().unwrap_or(file);
        base.strip_suffix(".toml").unwrap_or(base).to_owned()
    });
    Some(Scenario {
        name,
        file: file.to_owned(),
        description: raw.description.clone(),
        duration_s: duration?,
        mode: mode?,
        planner: planner?,
        fleet,
        arena: arena?,
        geofence: geofence?,
        flight,
        teams,
        agents,
        timeline: Timeline { events, paths },
        safety,
        radio,
        simulation,
        params,
        mocap,
        packed_ids,
        params_override,
    })
}

/// `[mocap]`: a source of a known scheme, a known transform, the frame not given twice.
fn mocap(rep: &mut Reporter<'_>, path: &TomlPath, raw: &RawMocap) -> Option<Mocap> {
    const SCHEMES: &str = "vrpn://HOST[:PORT], natnet://HOST[:PORT][?OPTIONS] or replay://FILE";
    let Some(source) = raw.source.as_deref() else {
        rep.push(
            path,
            ErrorKind::MissingKey,
            "no mocap source",
            "[mocap] without source",
            format!("source = {SCHEMES}"),
        );
        return None;
    };
    let sp = path.key("source");
    let rest = ["vrpn://", "natnet://", "replay://"]
        .iter()
        .find_map(|scheme| source.strip_prefix(scheme));
    match rest {
        Some(r) if !r.is_empty() && !r.starts_with('?') => {}
        _ => {
            rep.push(
                &sp,
                ErrorKind::OutOfRange,
                "not a mocap source URI",
                format!("\"{source}\""),
                SCHEMES,
            );
            return None;
        }
    }
    let transform = match raw.transform.as_deref() {
        None => FrameTransform::Identity,
        Some(t) => {
            let in_uri = source
                .split_once('?')
                .is_some_and(|(_, q)| q.split('&').any(|kv| kv.starts_with("frame=")));
            if in_uri {
                rep.push(
                    &path.key("transform"),
                    ErrorKind::Combination,
                    "frame given twice",
                    format!("transform = \"{t}\" and frame= in \"{source}\""),
                    "either transform or the URI's frame= option",
                );
                return None;
            }
            match t.parse::<FrameTransform>() {
                Ok(f) => f,
                Err(e) => {
                    rep.push(
                        &path.key("transform"),
                        ErrorKind::OutOfRange,
                        e.to_string(),
                        format!("\"{t}\""),
                        "\"z-up\" (default) or \"y-up\"",
                    );
                    return None;
                }
            }
        }
    };
    Some(Mocap {
        source: source.to_owned(),
        transform,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rep_for(text: &str) -> Reporter<'_> {
        Reporter::new("t.toml", text)
    }

    #[test]
    fn link_shapes() {
        let mut rep = rep_for("");
        let p = TomlPath::root().key("uri");
        let r = check_link(&mut rep, &p, "radio://0/80/2M/E7E7E7E701").map(|l| l.link);
        let link = Link::Radio {
            uri: "radio://0/80/2M/E7E7E7E701".into(),
            dongle: "0".into(),
        };
        assert_eq!(radio_packed_id(&link), Some(1));
        assert_eq!(r, Some(link));
        assert!(matches!(
            check_link(&mut rep, &p, "udp://127.0.0.1:19850").map(|l| l.link),
            Some(Link::Udp { .. })
        ));
        assert_eq!(rep.errors.len(), 0);
        // The radio crate's grammar: every part is checked, not only the shape.
        for bad in [
            "radio://0",
            "usb://0",
            "udp://",
            "radio://0/200",
            "radio://0/80/3M",
            "radio://0/80/2M/ZZZZ",
            "udp://h:99999",
        ] {
            assert!(check_link(&mut rep, &p, bad).is_none(), "{bad}");
        }
        assert_eq!(rep.errors.len(), 7);
        assert!(
            rep.errors
                .iter()
                .all(|e| e.allowed.starts_with("radio://DONGLE/CHANNEL"))
        );
        assert!(
            rep.errors[3]
                .message
                .contains("channel 200 is out of range 0..=125")
        );
        assert!(rep.errors[6].message.contains("port 99999 is out of range"));
    }

    #[test]
    fn channel_check_is_bounded_on_a_huge_arena() {
        let arena = Box3 {
            min_m: [-1e300, -1.0, 0.0],
            max_m: [1e300, 1.0, 2.0],
        };
        let rows = vec![(
            ObstacleRow {
                y_m: 0.0,
                obstacles: vec![Obstacle::Rectangle {
                    center: Vec2::new(0.0, 0.0),
                    width_m: 1.0,
                    height_m: 1.9,
                }],
            },
            vec![TomlPath::root().key("o")],
        )];
        let mut rep = rep_for("");
        check_channels(&mut rep, &rows, &arena, 0.24);
        // The 0.05 m gaps above and below the obstacle are found through its vertices.
        assert_eq!(rep.errors.len(), 2);
        assert!(
            rep.errors
                .iter()
                .all(|e| e.kind == ErrorKind::PinchedChannel)
        );
    }

    #[test]
    fn channel_membership_follows_obstacle_outlines() {
        let arena = Box3 {
            min_m: [-2.5, -2.5, 0.0],
            max_m: [2.5, 2.5, 2.0],
        };
        let rows = vec![ObstacleRow {
            y_m: 0.0,
            obstacles: vec![Obstacle::Rectangle {
                center: Vec2::new(0.0, 0.0),
                width_m: 1.0,
                height_m: 1.0,
            }],
        }];
        assert_eq!(channel_of(&rows, &arena, Vec2::new(-2.0, -1.0)), Some(0));
        assert_eq!(channel_of(&rows, &arena, Vec2::new(0.0, -0.4)), None);
        // Above the row's ordinate but beside the obstacle: channel 1.
        assert_eq!(channel_of(&rows, &arena, Vec2::new(2.0, 0.1)), Some(1));
        // On the ordinate beside the obstacle: the upper channel, as N_j = [Ybar_j, Ybar_j+1).
        assert_eq!(channel_of(&rows, &arena, Vec2::new(2.0, 0.0)), Some(1));
        // Below the ordinate, beside the obstacle: still channel 0.
        assert_eq!(channel_of(&rows, &arena, Vec2::new(2.0, -0.1)), Some(0));
    }
}
